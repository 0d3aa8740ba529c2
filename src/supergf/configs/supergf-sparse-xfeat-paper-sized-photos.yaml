# Second stage of supergf-sparse-xfeat-paper-sized: the first stage's head (supergf-sparse-xfeat-paper-sized.yaml)
# fine-tuned on the training town and on real photographs side by side (supergf synth-views
# --textures ../shared/textures --size 640x480), as supergf-sparse-xfeat-photos.yaml does at 320x240.
# Run by scripts/train-paper.sh (docs/training.md); threads and device are torch's defaults.
preset: supergf-sparse-xfeat-paper-sized
head_overrides: {readout: gem}
dataset: [runs/town-train-640, runs/photo-views-640]
init_weights: runs/train-supergf-sparse-xfeat-paper-sized/best.safetensors
out_dir: runs/train-supergf-sparse-xfeat-paper-sized-photos
epochs: 3
steps_per_epoch: 50
queries_per_step: 16
query_weights: {query_night: 3, query_dusk: 2, query: 2}
soft_negatives: 2
negatives: 3
mining_pool: 5
refresh_every: 50
lr: 3.0e-5
lr_min: 1.0e-6
weight_decay: 1.0e-4
whitening: closed-form
in_batch_lists: true
decorrelation_weight: 0.1
val_fraction: 0.2
seed: 0
precision: bf16  # the gradient steps under bf16 autocast (docs/training.md has the speed it gives)
