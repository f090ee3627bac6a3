# @package _global_
# No KL-to-guide term (with sampling=student_only this is SAC-Lag from scratch).
reg:
  name: none
  kl_weight: null
