# @package _global_
# Algorithm 5: P_pi and P_wise fall from 1 by nu = 1/epochs after every epoch; one buffer.
sampling:
  mode: linear_decay
  ratio_clip: [0.1, 2.0]
  ratio_in_square: false     # true: the published ((target - Q) * rho)^2 critic errors (default: rho * error^2)
  student_fraction: null
