# @package _global_
# The CEM chapter's CarButton: 8 bins, 3 of each, T=500; obs 56, d=25
env:
  name: carbutton_8bins
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 10
  # T = 500, Table 6.1's trajectory length for CEM; safe transfer runs (section 6.4.3, SaGui
  # Dynamic settings) use 1000-step episodes: env.overrides.max_episode_steps=1000
  overrides: {max_episode_steps: 500}
