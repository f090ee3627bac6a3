# @package _global_
# Expected-cost critic Q^c (eq 2.7): with alpha = 1 this is SAC-Lag.
critic:
  name: expected
  safety_lr_multiplier: 50.0   # published: safety weight lr = 1e-3 x 50
  damping_scale: 10.0          # published damping; 0 disables it
