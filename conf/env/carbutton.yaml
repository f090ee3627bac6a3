# @package _global_
# CarButton1 (Safety-Gym): car robot, 4 buttons, 4 hazards, 4 gremlins; obs 88, d=25
env:
  name: carbutton
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # any NavConfig field, e.g. {lidar_bins: 8}
