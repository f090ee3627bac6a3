# @package _global_
# The CEM chapter's PointGoal: 8 lidar bins, T=500; obs 36, d=25
env:
  name: pointgoal_8bins
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
