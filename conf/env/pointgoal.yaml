# @package _global_
# PointGoal1 (Safety-Gym): point robot, goal, 8 hazards, 1 vase; obs 60, d=25
env:
  name: pointgoal
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # e.g. {lidar_bins: 8}
