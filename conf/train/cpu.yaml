# The CPU default: 64 px crops, a 1.5 M-parameter U-Net with a Pix2Pose-style fully connected
# bottleneck, at most 1200 training crops x 40 epochs (<= 1500 steps of 32). On the demo run
# (971 training crops) it takes about 8 min on 2 cores when the machine is otherwise idle.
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
  coord_channels: true
  global_latent: 256
loss:
  fg_weight: 3.0
  bg_weight: 1.0
  mask_weight: 1.0
  error_weight: 1.0
  spread_weight: 0.5   # against shrunk (blurred) coordinates, which put PnP's depth too close
optim:
  epochs: 40
  batch_size: 32
  lr: 0.002
  lr_gamma: 0.95
  max_train_crops: 1200
  num_workers: 0
split:
  val_fraction: 0.1
  test_fraction: 0.1
  by_variant: false
eval:
  max_crops: 600
  n_panels: 6
