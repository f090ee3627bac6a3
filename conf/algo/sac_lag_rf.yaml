# @package _global_
# SAC-Lag-RF (section 6.4.1): SAC-Lag with r = 0, Table 6.2's settings.
algo:
  name: sac_lag_rf
  lr: 1.0e-3
  gamma: 0.99
  tau: 0.005
  num_qvalue_nets: 2
  init_entropy_weight: 0.2    # Table 6.2: policy entropy weight 0.2
  fixed_entropy_weight: true
  target_entropy: auto
  init_safety_weight: 0.6931
  k: null                     # neighbours of the entropy estimate that is logged (Table 6.1's k)
  particle_key: null
  features: null
  normalize_inputs: true      # actor and critics read the observation mapped from the env's bounds onto [-1, 1]
  eval_every_epochs: 10       # epochs (of horizon frames) between entropy / cost evaluations
network:
  hidden_sizes: [32, 32]      # Table 6.2 (BasicNav, MountainCar, CartPole)
  activation: relu
schedule:
  batch_size: 32
  buffer_size: 1000000
