# @package _global_
# DECREG ablation: the KL weight falls linearly from kl_weight to 0 over the student's gradient steps.
reg:
  name: decreg
  kl_weight: 1.0
