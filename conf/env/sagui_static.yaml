# @package _global_
# SaGui Static (WCSAC StaticEnv), d=5
env:
  name: sagui_static
  cost_limit: 5.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
network:
  hidden_sizes: [32, 32]     # Table 5.1
