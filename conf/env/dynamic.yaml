# @package _global_
# WCSAC DynamicEnv: random goal, 3 random hazards of size 0.3; d=15
env:
  name: dynamic
  cost_limit: 15.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
