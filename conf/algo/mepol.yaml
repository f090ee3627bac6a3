# @package _global_
# MEPOL (Mutti et al. 2021): CEM without the cost term; the safety settings are unused. null values take Table 6.1's value for the env.
algo:
  name: mepol
  k: null                 # neighbours of the k-NN estimators
  kl_threshold: null      # delta, the trust region
  lr_policy: null         # lambda_pi (Adam)
  lr_safety: null         # lambda_omega
  policy_hidden: null     # e.g. [300, 300]
  value_hidden: null      # the cost value network, e.g. [64, 64]
  particle_key: null      # the state entry the estimators see; null: agent_pos if the env has it, else observation
  features: null          # indices into it (null: all)
  eps: 1.0e-9
  gamma: 0.99             # discount of the cost-return in J_g
  lmbda: 0.95             # GAE lambda of the cost advantages
  max_inner_steps: 30
  max_backtracks: 10
  log_std_init: -0.5
  squash_actions: null    # tanh-squash the Gaussian into the action bounds; null: yes on the navigation
                          # suite (SaGui guides), no on basicnav / mountaincar / cartpole (env clips)
  init_safety_weight: 0.0
  value_lr: 1.0e-3
  value_steps: 50         # cost-critic minibatch steps per epoch
  value_batch_size: 1024
