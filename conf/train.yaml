# forge-train: a Pix2Pose-style estimator trained on the factory's frames, evaluated on held-out scenes.
#   forge-train data=RUN_DIR_OR_BOP_DIR out_dir=DIR             (CPU default, about 30 min on 2 cores on the demo run)
#   forge-train train=gpu data=... out_dir=DIR                  (the bigger config, device auto -> cuda)
defaults:
  - train_schema
  - hydra_quiet
  - train: cpu
  - _self_
data: ???
out_dir: ???
device: auto   # auto: cuda when torch sees one, else cpu
keep_checkpoints: 2   # per-epoch copies kept besides checkpoints/last.pt
