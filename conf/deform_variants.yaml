# forge-deform: N deformation variants per object (PLYs, stats.json, contact_sheet.png).
defaults:
  - deform_variants_schema
  - hydra_quiet
  - objects: household
  - deform: medium
  - _self_
n_variants: 3
run_seed: 0
out_dir: ???
sheet_variants: 3
tile: 160
