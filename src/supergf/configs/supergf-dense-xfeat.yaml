# First stage of supergf-dense-xfeat: trained on the synthetic town-train (supergf synth --preset
# town-train --seed 1 --size 320x240); best.safetensors (step 150 of 200, picked on the held-out
# 20 % of the training town's queries) starts the second stage (docs/models.md).
# Deviations from the paper's recipe (Sec. 3.4), all measured in docs/training.md:
# - the tokenizer starts from a k-means of the training cells (docs/model.md);
# - the whitening is only a centring while training and is refitted in closed form for every
#   validation and export (a learned whitening collapses the head from the first AdamW step);
# - each query is ranked against all 96 candidates of its step (in-batch lists), 16 queries a
#   step, 3 random S = 0 negatives and 2 soft ones per query instead of 100 mined negatives;
# - 200 steps, validated every 50 (the paper: 350 epochs of 10k queries);
# - training queries drawn by condition: 3x night, 2x dusk, the rest 1x (query_weights).
# It trains without the token centring, which supergf-dense-xfeat-whiten.yaml fits after the
# second stage (docs/training.md).
preset: supergf-dense-xfeat
head_overrides: {token_centring: 0}
dataset: runs/town-train
out_dir: runs/train-supergf-dense-xfeat
resolution: [320, 240]
max_keypoints: 512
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
threads: 2
