# Shared Hydra settings: no outputs/ folders, no working-directory change, logs to stdout.
defaults:
  - override hydra/job_logging: stdout
hydra:
  run:
    dir: .
  sweep:
    dir: .
    subdir: ${hydra.job.num}
  output_subdir: null
  job:
    chdir: false
