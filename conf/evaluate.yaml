defaults:
  - override hydra/job_logging: disabled
  - _self_

run_dir: null          # a finished run directory (holds policy.pt and .hydra/config.yaml)
episodes: 1000
seed: 12345            # seed of the evaluation worlds
num_envs: null         # worlds stepped together; null = the env config's eval_num_envs
exploration: deterministic   # or random (sample actions)
out_dir: null          # where eval.json goes; null = run_dir
hydra:
  run:
    dir: ${oc.select:run_dir,.}/eval_hydra
  output_subdir: null
