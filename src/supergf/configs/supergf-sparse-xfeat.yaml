# The supergf-sparse-xfeat recipe: the supergf-dense-xfeat recipe (docs/training.md) on XFeat's
# 512 best keypoints at 320x240, the cluster templates started from a k-means of the keys (the way
# NetVLAD starts, docs/model.md), plus the attention decorrelation loss (eq. 10, weight 0.1).
# Training queries are drawn by condition (query_weights: 3x night, 2x dusk, the rest 1x), and
# validation runs every 50 steps.
# It trains the paper's readout (encoder and GeM); the shipped file's readout is fitted on it by
# supergf-sparse-xfeat-slots.yaml after the second stage (docs/training.md).
preset: supergf-sparse-xfeat
head_overrides: {readout: gem}
dataset: runs/town-train
out_dir: runs/train-supergf-sparse-xfeat
resolution: [320, 240]
max_keypoints: 512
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
threads: 2
