# @package _global_
# STUSAM ablation (section 5.4.2): the student collects every sample (with reg=none: SAC-Lag from scratch).
sampling:
  mode: student_only
  ratio_clip: [0.1, 2.0]
  ratio_in_square: false     # true: the published ((target - Q) * rho)^2 critic errors (default: rho * error^2)
  student_fraction: null
