# @package _global_
# PPO-Lagrangian (Ray, Achiam and Amodei, 2019), objective-penalised form, for recipes/onpolicy.py.
# Defaults: openai/safety-starter-agents (safe_rl/pg/run_agent.py run_polopt_agent, agents.py PPOAgent,
# algos.py ppo_lagrangian, network.py mlp_actor_critic).
algo:
  name: ppo_lag
  hidden_sizes: null        # null: network.hidden_sizes (2x256, their scripts/experiment.py; an env config may set it)
  activation: tanh          # mlp_actor_critic
  log_std_init: -0.5        # mlp_gaussian_policy
  gamma: 0.99
  lmbda: 0.97
  cost_gamma: 0.99
  cost_lmbda: 0.97
  clip_epsilon: 0.2
  pi_lr: 3.0e-4
  train_pi_iters: 80
  target_kl: 0.01
  kl_margin: 1.2            # early stop once KL > 1.2 x target_kl
  vf_lr: 1.0e-3
  train_v_iters: 80
  entropy_coeff: 0.0        # ent_reg
  penalty_init: 1.0
  penalty_lr: 5.0e-2
  multiplier: softplus      # softplus (theirs) | clamp
  penalty_form: objective   # objective (theirs: clipped reward surrogate - nu * cost surrogate) | advantage
