# On-policy baselines of chapter 4: PPO-Lagrangian and CPO.
#   python recipes/onpolicy.py algo=ppo_lag env=static
#   python recipes/onpolicy.py algo=cpo env=pointgoal env.num_envs=10
defaults:
  - env_overrides_open   # env.overrides.<setting>=value needs no + (torchrl_safe/training/hydra_support.py)
  - network: default     # hidden sizes when algo.hidden_sizes is null (an env config may set them)
  - logger: csv
  - algo: ppo_lag        # ppo_lag | cpo
  - env: spy_unimodal
  - _self_

cost_limit: null          # episode cost limit d; null = the env's default
seed: 0
epochs: 100               # Table 3.1's budget (100 x 30 000 steps); run_polopt_agent's default is 50
steps_per_epoch: 30000    # the dissertation's epoch (30 000 steps, Tables 3.1 / 4.1); run_polopt_agent's default is 4000
eval_episodes: 1000       # episodes of the final risk-aware evaluation
eval_exploration: deterministic  # the policy's mean (as recipes/wcsac.py) | random (sampled actions)
eval_every_epochs: 0      # periodic evaluations (0: only the final one)
eval_episodes_during_training: 10
checkpoint_every_epochs: 1
resume: false
device: cpu
threads: 1

hydra:
  run:
    dir: outputs/onpolicy/${run_name:${hydra.job.override_dirname}}
  sweep:
    dir: multirun/onpolicy/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${run_name:${hydra.job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "__"
        exclude_keys: [resume, eval_episodes, logger, threads]
