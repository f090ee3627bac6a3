# @package _global_
# The CEM chapter's CarButton: 8 bins, 3 of each, T=500; obs 56, d=25
env:
  name: carbutton_8bins
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
