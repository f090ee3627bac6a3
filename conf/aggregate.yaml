defaults:
  - override hydra/job_logging: disabled
  - _self_

sweep_dir: null        # a Hydra multirun directory
group_out: [seed]      # overrides averaged over (the rest define a setting)
hydra:
  run:
    dir: .
  output_subdir: null
