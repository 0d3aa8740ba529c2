# Last stage of supergf-sparse-xfeat-paper-sized: the preset's "slots" readout fitted in closed form on the
# clustering of the second stage (supergf-sparse-xfeat-paper-sized-photos.yaml), no gradient step, as
# supergf-sparse-xfeat-slots.yaml does: each of the 512 slots projected onto 8 principal directions,
# concatenated, then PCA-whitened to 1024, all fitted on the two datasets' images (up to 8192).
# Run by scripts/train-paper.sh (docs/training.md); threads and device are torch's defaults.
preset: supergf-sparse-xfeat-paper-sized
dataset: [runs/town-train-640, runs/photo-views-640]
init_weights: runs/train-supergf-sparse-xfeat-paper-sized-photos/best.safetensors
out_dir: runs/train-supergf-sparse-xfeat-paper-sized-slots
epochs: 0
steps_per_epoch: 50
queries_per_step: 16
whitening: closed-form
val_fraction: 0.2
seed: 0
