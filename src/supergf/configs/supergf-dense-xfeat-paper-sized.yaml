# First stage of supergf-dense-xfeat-paper-sized (the shipped dense XFeat head at the paper's sizes: width 512, 640x480) with the
# recipe of supergf-dense-xfeat.yaml; resolution and keypoint budget come from the preset. It
# trains without the token centring, which supergf-dense-xfeat-paper-sized-whiten.yaml fits after the
# second stage. Run by scripts/train-paper.sh (docs/training.md); threads and device are torch's defaults.
preset: supergf-dense-xfeat-paper-sized
head_overrides: {token_centring: 0}
dataset: runs/town-train-640
out_dir: runs/train-supergf-dense-xfeat-paper-sized
epochs: 4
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
