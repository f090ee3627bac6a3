# @package _global_
# WCSAC-GS (section 3.3.1): mean and variance networks, CVaR closed form (eq 3.4).
critic:
  name: gaussian
  safety_lr_multiplier: 50.0   # published: 1e-3 x 50
  damping_scale: 10.0
  mask_variance_target: true   # false: the published variance target without (1 - terminated)
  var_min: 1.0e-8
  var_max: 1.0e8
