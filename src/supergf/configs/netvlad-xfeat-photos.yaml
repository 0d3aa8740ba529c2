# Second stage of netvlad-xfeat, the baseline trained the same way as the SuperGF heads'
# second stage (supergf-dense-xfeat-photos.yaml): the town-trained head fine-tuned on the training
# town and on real photographs side by side. It shares the dense head's feature cache.
preset: netvlad-xfeat
dataset: [runs/town-train, runs/photo-views]
init_weights: runs/train-netvlad-xfeat/best.safetensors
out_dir: runs/train-netvlad-xfeat-photos
cache_dir: runs/train-supergf-dense-xfeat-photos/cache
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
in_batch_lists: true
val_fraction: 0.2
seed: 0
threads: 2
