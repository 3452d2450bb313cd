# forge-generate: objects -> variants -> physics-dropped scenes -> committed zarr shards.
# Every group below is a typed schema (jobs/generate.py); a bad value stops the run before any work.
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

hydra:
  job:
    config:
      override_dirname:
        exclude_keys: [run_dir, cluster, cluster.mode, cluster.address, cluster.num_cpus, cluster.max_in_flight,
                       debug.fail_shards]
