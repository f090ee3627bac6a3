# @package _global_
# WCSAC-IQN (section 4.2): implicit quantile network, CVaR sample mean (eq 4.4).
critic:
  name: iqn
  safety_lr_multiplier: 20.0   # published: 1e-3 x 20
  damping_scale: 10.0
  num_quantiles: 20            # N
  num_target_quantiles: 20     # N'
  num_cvar_quantiles: 20       # K
  kappa: 1.0
  fractions: uniform           # uniform (dissertation, 1/N' average) | random_width (published)
  embedding_dim: 64            # cosine features of tau
  head_hidden_sizes: []        # layers after the product phi(s,a) * psi(tau)
  embedding_activation: relu   # relu (IQN) | sigmoid (published)
  quantile_floor: null         # published: 1.0e-8
  # One draw of the N, N' and K fractions per update, used by every batch row: the same unbiased
  # estimates of eq 4.3-4.4 at about half the step cost. false: a fresh draw per batch row, as the
  # published code and IQN do (about 2x the Gaussian step). On Spy-Bimodal at alpha = 0.1 both met
  # CVaR_0.1 <= 15 in every seed (benchmarks/results/spy_risk.md).
  share_fractions: true
