# @package _global_
# Spy-Bimodal (section 4.3.1): early retirement after 5 missions, d = 15, 2x16 networks.
env:
  name: spy_bimodal
  cost_limit: 15.0
  # The critic sees the mission counter and episodes are short (T = 100), so the buffer-averaged
  # constraint is held to the state-averaged limit (see torchrl_safe.conventions.discounted_cost_limit);
  # `initial` is the dissertation's formula.
  cost_limit_mode: state_average
  num_envs: 1
  eval_num_envs: 500
  overrides: {}        # e.g. {retirement_check: every, n_missions: 99} for the published code
network:
  hidden_sizes: [16, 16]
