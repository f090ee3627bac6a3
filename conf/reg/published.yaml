# @package _global_
# The published code's KL weight 0.1 * omega + 0.01.
reg:
  name: published
  kl_weight: null
