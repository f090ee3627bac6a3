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
logger:
  backend: csv
  project: torchrl-safe
algo:
  name: cpo
  hidden_sizes: null
  activation: tanh
  log_std_init: -0.5
  gamma: 0.99
  lmbda: 0.97
  cost_gamma: 0.99
  cost_lmbda: 0.97
  target_kl: 0.01
  damping: 0.1
  cg_iters: 10
  backtrack_coeff: 0.8
  backtrack_iters: 10
  vf_lr: 0.001
  train_v_iters: 80
cost_limit: 15.0
seed: 2
epochs: 20
steps_per_epoch: 15000
eval_episodes: 100
eval_exploration: deterministic
eval_every_epochs: 0
eval_episodes_during_training: 10
checkpoint_every_epochs: 1
resume: false
device: cpu
threads: 1
