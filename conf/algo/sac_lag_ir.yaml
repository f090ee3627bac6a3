# @package _global_
# SAC-Lag-IR (section 6.4.1): SAC-Lag on the k-NN intrinsic reward log(||s - s^kNN|| + 1), Table 6.2's settings.
algo:
  name: sac_lag_ir
  lr: 1.0e-3
  gamma: 0.99
  tau: 0.005
  num_qvalue_nets: 2
  init_entropy_weight: 0.2
  fixed_entropy_weight: true
  target_entropy: auto
  init_safety_weight: 0.6931
  k: null
  particle_key: null
  features: null
  normalize_inputs: true      # actor and critics read the observation mapped from the env's bounds onto [-1, 1]
  eval_every_epochs: 10
  intrinsic_k: 10             # the k-th neighbour of the intrinsic reward
  intrinsic_source: window    # where the neighbour comes from: window (the recent states, scored when collected)
                              # | batch (the other rows of each sampled batch, scored when sampled: Seo et al.'s
                              # off-policy form, which the text cites; needs intrinsic_k < schedule.batch_size)
  intrinsic_window: 10000     # recent states remembered (intrinsic_source=window)
  intrinsic_scale: 1.0
network:
  hidden_sizes: [32, 32]
  activation: relu
schedule:
  batch_size: 32
  buffer_size: 1000000
