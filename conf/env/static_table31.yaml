# @package _global_
# WCSAC StaticEnv with the first published code's -0.02 reward per step (Table 3.1's random-policy return -20.10); d=15
env:
  name: static_table31
  cost_limit: 15.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}
