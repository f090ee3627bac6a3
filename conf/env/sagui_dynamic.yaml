# @package _global_
# SaGui Dynamic: PointGoal1 layout; d=25
env:
  name: sagui_dynamic
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
