# @package _global_
# FIXREG ablation: a fixed KL weight.
reg:
  name: fixreg
  kl_weight: 0.1
