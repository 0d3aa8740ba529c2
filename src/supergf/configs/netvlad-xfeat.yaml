# The shipped netvlad-xfeat model (src/supergf/weights/), the NetVLAD baseline of the training issue:
# the same data and recipe as supergf-sparse-xfeat.yaml (in-batch lists, 16 queries a step, 450 steps,
# queries drawn 3x night, 2x dusk, validation every 50), starting from a k-means vocabulary of the
# cached XFeat descriptors. 388 s on 2 cores; best.safetensors (step 250, picked on the held-out 20 %
# of the training town's queries) is what ships.
preset: netvlad-xfeat
dataset: runs/town-train
out_dir: runs/train-netvlad-xfeat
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
in_batch_lists: true
val_fraction: 0.2
seed: 0
threads: 2
