# Last stage of supergf-dense-xfeat-paper-sized: the second stage's file (supergf-dense-xfeat-paper-sized-photos.yaml)
# with the preset's token centring fitted, then its closed-form whitening refitted on every image of
# both datasets (up to 8192), no gradient step, as supergf-dense-xfeat-whiten.yaml does.
# Run by scripts/train-paper.sh (docs/training.md); threads and device are torch's defaults.
preset: supergf-dense-xfeat-paper-sized
dataset: [runs/town-train-640, runs/photo-views-640]
init_weights: runs/train-supergf-dense-xfeat-paper-sized-photos/best.safetensors
out_dir: runs/train-supergf-dense-xfeat-paper-sized-whiten
epochs: 0
steps_per_epoch: 50
queries_per_step: 16
whitening: closed-form
whitening_images: 8192
val_fraction: 0.2
seed: 0
