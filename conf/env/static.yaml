# @package _global_
# WCSAC StaticEnv: pinned goal (1.1,1.1), one 0.7 hazard at the centre; ends at the goal; d=15
env:
  name: static
  cost_limit: 15.0
  num_envs: 1
  eval_num_envs: 10
  overrides: {}        # e.g. {reward_offset: -0.2} (chapter 3's text; -0.02 in the first published code)
