# @package _global_
# torchrl's stock SACLoss: the unconstrained baseline (costs are logged, not used).
algo:
  name: sac
  lr: 1.0e-3
  gamma: 0.99
  tau: 0.005
  num_qvalue_nets: 2
  init_entropy_weight: 0.6931
  fixed_entropy_weight: false
  target_entropy: auto
  init_safety_weight: 0.6931
