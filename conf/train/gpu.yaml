# A bigger config for one GPU: Pix2Pose's 128 px crops, a wider and deeper U-Net, all crops.
# Plain crops are cached in host memory (about 270 kB per crop at 128 px: 30 k crops ~ 8 GB);
# set train.cache=false to read frames per sample instead (slower, no memory bound).
seed: 0
cache: true
crop:
  size: 128
  enlarge: 1.5
  bbox: visib
  min_visib_fract: 0.1
  min_px_visib: 100
  targets_only: true
augment:
  aug_prob: 0.5
model:
  base_channels: 32
  depth: 4
optim:
  epochs: 60
  batch_size: 64
  lr: 0.001
  lr_gamma: 0.96
  max_train_crops: 0
  num_workers: 8
eval:
  max_crops: 0
  n_panels: 8
  batch_size: 128
