# @package _global_
# SAC with a Lagrangian safety weight on the critic's risk measure (eq 2.6-2.9, 3.13-3.14).
algo:
  name: sac_lag
  lr: 1.0e-3
  gamma: 0.99
  tau: 0.005                  # Polyak 0.995
  num_qvalue_nets: 2
  init_entropy_weight: 0.6931 # softplus(0), as published
  fixed_entropy_weight: false
  target_entropy: auto        # -|A|
  init_safety_weight: 0.6931
  safety_actions: buffer      # eq 3.14's risk at the buffer's actions (published) | policy (a ~ pi, as the text writes it)
