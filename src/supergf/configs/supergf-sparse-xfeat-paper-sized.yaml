# First stage of supergf-sparse-xfeat-paper-sized (the shipped sparse XFeat head at the paper's sizes: width 512, 640x480, 512 slots
# refined 6 times, every one of the 2048 extracted keypoints) with the recipe of
# supergf-sparse-xfeat.yaml; resolution and keypoint budget come from the preset. It trains the
# paper's readout; supergf-sparse-xfeat-paper-sized-slots.yaml fits the preset's after the second stage.
# Run by scripts/train-paper.sh (docs/training.md); threads and device are torch's defaults.
preset: supergf-sparse-xfeat-paper-sized
head_overrides: {readout: gem}
dataset: runs/town-train-640
out_dir: runs/train-supergf-sparse-xfeat-paper-sized
epochs: 9
steps_per_epoch: 50
queries_per_step: 16
query_weights: {query_night: 3, query_dusk: 2}
soft_negatives: 2
negatives: 3
mining_pool: 5
refresh_every: 50
lr: 1.0e-4
lr_min: 1.0e-6
weight_decay: 1.0e-4
whitening: closed-form
in_batch_lists: true
decorrelation_weight: 0.1
val_fraction: 0.2
seed: 0
precision: bf16  # the gradient steps under bf16 autocast (docs/training.md has the speed it gives)
