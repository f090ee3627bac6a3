# @package _global_
env:
  name: basicnav
  cost_limit: 10.0
  num_envs: 1
  overrides: {}
