# @package _global_
env:
  name: cartpole
  cost_limit: 5.0
  num_envs: 1
  overrides: {}
