# forge-preview: one scene of the embedded default as a PNG contact sheet.
defaults:
  - preview_schema
  - hydra_quiet
  - objects: household
  - deform: medium
  - scene: default
  - camera: default
  - render: default
  - _self_
out: preview.png
seed: 0
n_variants: 2
max_views: 6
