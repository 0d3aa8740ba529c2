# Smoke-test config: a few seconds on a tiny synthetic town. Not for real models.
preset: supergf-dense-xfeat
resolution: [160, 120]
max_keypoints: 256
head_overrides: {dim: 64, heads: 2, mlp_dim: 128, out_dim: 64}
epochs: 2
steps_per_epoch: 4
queries_per_step: 4
negatives: 8
mining_pool: 64
refresh_every: 2
val_fraction: 0.25
