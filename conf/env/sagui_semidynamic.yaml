# @package _global_
# SaGui Semi-dynamic: car, fixed hazards and vases, random goal; d=8
env:
  name: sagui_semidynamic
  cost_limit: 8.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
network:
  hidden_sizes: [64, 64]     # Table 5.1
