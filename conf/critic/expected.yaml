# The expected-cost critic of SAC-Lag (eq 2.7): Gamma = Q^c whatever alpha.
critic:
  name: expected
  safety_lr_multiplier: 50.0   # published SAC-Lag / WCSAC-GS: lr x 50 for the safety weight
  damping_scale: 10.0          # k_delta of the damping term (published: 10)
