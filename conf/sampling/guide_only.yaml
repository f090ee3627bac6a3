# @package _global_
# GUISAM ablation (section 5.4.2): the guide collects every sample.
sampling:
  mode: guide_only
  ratio_clip: [0.1, 2.0]
  ratio_in_square: false     # true: the published ((target - Q) * rho)^2 critic errors (default: rho * error^2)
  student_fraction: null
