# Shared Hydra settings: no outputs/ folders, no working-directory change, logs to stdout. A -m sweep's
# own bookkeeping (multirun.yaml, one empty folder per point) goes to the temp dir, not the user's cwd:
# forge-generate puts each point's data under run_dir itself.
defaults:
  - override hydra/job_logging: stdout
hydra:
  run:
    dir: .
  sweep:
    dir: ${oc.env:TMPDIR,/tmp}/poseforge-sweeps/${now:%Y%m%d-%H%M%S-%f}
    subdir: ${hydra.job.num}
  output_subdir: null
  job:
    chdir: false
