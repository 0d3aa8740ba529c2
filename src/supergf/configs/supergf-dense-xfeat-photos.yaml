# Second stage of supergf-dense-xfeat: the town-trained head (supergf-dense-xfeat.yaml) fine-tuned
# on the training town and on real photographs side by side (supergf synth-views --textures
# ../shared/textures --out runs/photo-views: 255 photographs, none of the real checks', each one
# place with 6 query views under random perspective, light and sensor; docs/training.md).
# Otherwise the supergf-dense-xfeat recipe, at a lower learning rate.
preset: supergf-dense-xfeat
head_overrides: {token_centring: 0}
dataset: [runs/town-train, runs/photo-views]
init_weights: runs/train-supergf-dense-xfeat/best.safetensors
out_dir: runs/train-supergf-dense-xfeat-photos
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
whitening: closed-form
in_batch_lists: true
val_fraction: 0.2
seed: 0
threads: 2
