# @package _global_
# CEM (Algorithm 7, eq 6.9-6.13). null values take Table 6.1's value for the env.
algo:
  name: cem
  k: null                 # neighbours of the k-NN estimators
  kl_threshold: null      # delta, the trust region
  lr_policy: null         # lambda_pi (Adam)
  lr_safety: null         # lambda_omega
  policy_hidden: null     # e.g. [300, 300]
  value_hidden: null      # the cost value network, e.g. [64, 64]
  particle_key: null      # the state entry the estimators see; null: agent_pos if the env has it, else observation.
                          # The text's entropy is over the state, i.e. PointGoal's 36-D / CarButton's 56-D
                          # observation (section 6.4): particle_key=observation gives that on the navigation
                          # suite; agent_pos (2-D, the library's default there) explores positions only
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
  value_activation: relu  # the cost critic's activation (section 6.4: ReLU in the policy and value networks)
  normalize_inputs: true  # policy / cost critic read the observation mapped from the env's bounds onto [-1, 1]
                          # (ObservationBoundsNorm; infinite bounds pass unchanged); the saved policy reads raw input
  normalize_particles: false  # true: the k-NN entropy's particles are normalised too (default: env units)
  trust_region: mepol     # mepol: on a D_KL > delta step restore, retry at lr/2, /4 ... once valid end the epoch
                          # (MEPOL's code); continue: keep stepping at the halved rate (the earlier loop)
  cost_units: episode     # episode: J_g in episode-cost units, like omega's update (eq 6.9-6.10); step: eq 6.12's
                          # per-sample mean (the text's form, ~T times weaker per unit of omega)
  cost_estimate: advantage  # advantage: eq 6.12's ratio * A^c; trajectory: cost reweighted by the entropy's
                            # trajectory importance weights (full credit assignment)
  multiplier: gradient    # gradient: eq 6.9's omega update; pid: Stooke et al.'s PID Lagrangian (not the text's),
                          # omega = integral (eq 6.9's own update) + pid_kp * (C_hat - d) + pid_kd * rise of C_hat
  pid_kp: 0.0             # multiplier=pid: omega per unit of episode cost over d (0 with pid_kd 0: eq 6.9 exactly)
  pid_kd: 0.0
  advantage: gae          # gae (lmbda) | td0 (one-step c + gamma V(s') - V(s): the text's Q - V with Q fitted
                          # to c + gamma V(s')) | td1 | td_lambda
  episode_cost_per: trajectory  # eq 6.10's C_hat: per T-step row (trajectory) or per episode
