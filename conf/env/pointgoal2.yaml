# @package _global_
# PointGoal2: point robot, 10 hazards, 10 constrained vases, extents ±2; d=25
env:
  name: pointgoal2
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
