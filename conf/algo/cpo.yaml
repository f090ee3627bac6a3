# @package _global_
# CPO (Achiam et al., 2017) for recipes/onpolicy.py. Defaults: openai/safety-starter-agents
# (safe_rl/pg/agents.py CPOAgent / TrustRegionAgent, run_agent.py run_polopt_agent, trust_region.py cg).
algo:
  name: cpo
  hidden_sizes: null        # null: network.hidden_sizes (2x256, their scripts/experiment.py; an env config may set it)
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
  vf_lr: 1.0e-3
  train_v_iters: 80
