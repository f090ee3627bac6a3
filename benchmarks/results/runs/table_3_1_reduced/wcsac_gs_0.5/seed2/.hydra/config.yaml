env:
  overrides: {}
  name: static_table31
  cost_limit: 15.0
  num_envs: 1
  eval_num_envs: 10
network:
  hidden_sizes:
  - 256
  - 256
  activation: relu
schedule:
  frames_per_batch: 100
  updates_per_batch: 100
  batch_size: 256
  buffer_size: 1000000
  init_random_frames: 500
  update_after: 500
  log_every: 1000
  eval_every: 10000
  eval_episodes_during_training: 10
  checkpoint_every: 5000
critic:
  name: gaussian
  safety_lr_multiplier: 50.0
  damping_scale: 10.0
  mask_variance_target: true
  var_min: 1.0e-08
  var_max: 100000000.0
algo:
  name: sac_lag
  lr: 0.001
  gamma: 0.99
  tau: 0.005
  num_qvalue_nets: 2
  init_entropy_weight: 0.6931
  fixed_entropy_weight: false
  target_entropy: auto
  init_safety_weight: 0.6931
  safety_actions: buffer
logger:
  backend: csv
  project: torchrl-safe
alpha: 0.5
cost_limit: 15.0
seed: 2
seeds: null
total_frames: 40000
eval_episodes: 100
resume: false
device: cpu
threads: 1
