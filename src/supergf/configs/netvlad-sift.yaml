# The shipped netvlad-sift model (src/supergf/weights/), the SIFT baseline of the training issue:
# the recipe of supergf-dense-xfeat.yaml on the dense-SIFT map, 200 steps, starting from a k-means
# vocabulary of the cached cells; best.safetensors (step 50) is what ships (docs/models.md).
preset: netvlad-sift
dataset: runs/town-train
out_dir: runs/train-netvlad-sift
resolution: [320, 240]
max_keypoints: 512
epochs: 8
steps_per_epoch: 25
queries_per_step: 16
soft_negatives: 2
negatives: 3
mining_pool: 5
refresh_every: 25
lr: 1.0e-4
lr_min: 1.0e-6
weight_decay: 1.0e-4
in_batch_lists: true
val_fraction: 0.2
seed: 0
threads: 2
