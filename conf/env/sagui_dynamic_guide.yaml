# @package _global_
# SaGui Dynamic guide: goal-free, ends outside the extents; d=20
env:
  name: sagui_dynamic_guide
  cost_limit: 20.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
