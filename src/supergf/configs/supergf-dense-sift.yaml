# The shipped supergf-dense-sift model: trained on the synthetic town-train (320x240, seed 1) on 2 CPU cores.
# Deviations from the paper's recipe (Sec. 3.4), all for a run of well under 45 minutes on 2 cores:
# 15 hard negatives instead of 100, 300 steps (the paper: 350 epochs of 10k queries).
preset: supergf-dense-sift
dataset: runs/town-train
out_dir: runs/train-supergf-dense-sift
resolution: [320, 240]
max_keypoints: 512
epochs: 4
steps_per_epoch: 75
queries_per_step: 4
soft_negatives: 2
negatives: 15
mining_pool: 500
refresh_every: 75
lr: 1.0e-4
lr_min: 1.0e-6
weight_decay: 1.0e-4
decorrelation_weight: 0.1
val_fraction: 0.05
seed: 0
threads: 1
