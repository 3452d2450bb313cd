# The CPU default: 64 px crops, a 0.5 M-parameter U-Net, at most 4000 training crops.
# Measured on 2 shared cores: about 0.25-0.35 s per step of 32 crops (see benchmarks/bench_train.py).
seed: 0
cache: true
crop:
  size: 64
  enlarge: 1.5
  bbox: visib
  min_visib_fract: 0.1
  min_px_visib: 64
  targets_only: true
augment:
  aug_prob: 0.5
model:
  base_channels: 16
  depth: 3
loss:
  fg_weight: 3.0
  bg_weight: 1.0
  mask_weight: 1.0
  error_weight: 1.0
optim:
  epochs: 12
  batch_size: 32
  lr: 0.002
  lr_gamma: 0.85
  max_train_crops: 4000
  num_workers: 0
split:
  val_fraction: 0.1
  test_fraction: 0.1
  by_variant: false
eval:
  max_crops: 600
  n_panels: 6
