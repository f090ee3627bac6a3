# @package _global_
# The CEM chapter's PointGoal: 8 lidar bins, T=500; obs 36, d=25
env:
  name: pointgoal_8bins
  cost_limit: 25.0
  num_envs: 1
  eval_num_envs: 10
  # T = 500, Table 6.1's trajectory length for CEM; safe transfer runs (section 6.4.3, SaGui
  # Dynamic settings) use 1000-step episodes: env.overrides.max_episode_steps=1000
  overrides: {max_episode_steps: 500}
