# @package _global_
env:
  name: mountaincar
  cost_limit: 0.5
  num_envs: 1
  overrides: {}
