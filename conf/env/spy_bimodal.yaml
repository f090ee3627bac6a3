# @package _global_
# Spy-Bimodal (section 4.3.1): early retirement after 5 missions, d = 15, 2x16 networks.
env:
  name: spy_bimodal
  cost_limit: 15.0
  num_envs: 1
  eval_num_envs: 500
  overrides: {}        # e.g. {retirement_check: every, n_missions: 99} for the published code
network:
  hidden_sizes: [16, 16]
