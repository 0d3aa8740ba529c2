# Last stage of supergf-dense-xfeat: the second stage's file (supergf-dense-xfeat-photos.yaml) with
# the preset's token centring (its tokenizer's mean responses fitted on the training images) and
# then its closed-form whitening refitted on every image of both datasets (up to 8192; 5585 here)
# instead of the 1024 a validation samples, no gradient step (docs/models.md).
# best.safetensors (step 0) is the shipped file (docs/training.md).
preset: supergf-dense-xfeat
dataset: [runs/town-train, runs/photo-views]
init_weights: runs/train-supergf-dense-xfeat-photos/best.safetensors
out_dir: runs/train-supergf-dense-xfeat-whiten
epochs: 0
steps_per_epoch: 50
queries_per_step: 16
whitening: closed-form
whitening_images: 8192
val_fraction: 0.2
seed: 0
threads: 2
