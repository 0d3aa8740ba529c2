# Last stage of supergf-sparse-xfeat: the "slots" readout (SuperGFSparse) fitted in closed form on
# the clustering of the second stage (supergf-sparse-xfeat-photos.yaml), no gradient step: each
# slot projected onto 32 principal directions, the 128 slots concatenated, then PCA-whitened
# to 1024 dimensions, all fitted on the two datasets' images (up to 8192, twice the 4096 dimensions).
# best.safetensors (step 0) is the shipped file (docs/training.md).
preset: supergf-sparse-xfeat
dataset: [runs/town-train, runs/photo-views]
init_weights: runs/train-supergf-sparse-xfeat-photos/best.safetensors
out_dir: runs/train-supergf-sparse-xfeat-slots
epochs: 0
steps_per_epoch: 50
queries_per_step: 16
whitening: closed-form
val_fraction: 0.2
seed: 0
threads: 2
