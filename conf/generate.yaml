# forge-generate: objects -> variants -> physics-dropped scenes -> committed zarr shards.
# Every group below is a typed schema (jobs/generate.py); a bad value stops the run before any work.
# A sweep (-m key=a,b run_dir=R) puts each point in R/<swept keys>=<values> and records R/sweep.json.
defaults:
  - generate_schema
  - hydra_quiet
  - objects: household
  - deform: medium
  - scene: default
  - camera: default
  - render: default
  - storage: default
  - cluster: local
  - _self_

run_dir: runs/demo
seed: 0
run:
  n_shards: 4
  scenes_per_shard: 2
  n_variants: 8
  variant_chunk: 4
