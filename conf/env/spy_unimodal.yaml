# @package _global_
# Spy-Unimodal (section 4.3.1): 100 missions, d = 25, 2x16 networks, 30 000 steps.
env:
  name: spy_unimodal
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 500
  overrides: {}        # e.g. {n_missions: 99} for the published code's horizon
network:
  hidden_sizes: [16, 16]
