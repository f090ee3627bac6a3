# Chapter 6: task-agnostic safe exploration.
#   python recipes/cem.py env=basicnav algo=cem          # CEM (Algorithm 7)
#   python recipes/cem.py env=mountaincar algo=mepol     # MEPOL (no cost term)
#   python recipes/cem.py env=basicnav algo=sac_lag_rf   # SAC-Lag, reward-free (r = 0)
#   python recipes/cem.py env=basicnav algo=sac_lag_ir   # SAC-Lag, k-NN intrinsic reward
# Settings left null take Table 6.1's value for the env (torchrl_safe.objectives.cem.TABLE_6_1).
defaults:
  - env_overrides_open   # env.overrides.<setting>=value needs no + (torchrl_safe/training/hydra_support.py)
  - env: basicnav
  - critic: expected      # SAC-Lag variants: the expected-cost critic (alpha = 1)
  - network: default      # SAC-Lag variants (their algo config sets Table 6.2's sizes)
  - schedule: default     # SAC-Lag variants
  - logger: csv
  - algo: cem             # cem | mepol | sac_lag_rf | sac_lag_ir
  - _self_

seed: 0
seeds: null               # SAC-Lag variants: a list, e.g. [0,1,2], trains these runs in one process (one batched
                          # update per step), each in its own subdirectory; cem / mepol: a Hydra sweep (-m seed=0,1,2)
epochs: null              # null: Table 6.1 (BasicNav 200, MountainCar/CartPole 300, ...)
num_trajectories: 20      # trajectories per epoch ("the number of episodes is 20")
horizon: null             # T; null: the env's max_episode_steps (Table 6.1's T)
cost_limit: null          # d; null: the env config's
alpha: 1.0                # SAC-Lag variants: risk-neutral expected-cost constraint
total_frames: null        # SAC-Lag variants: null = epochs * horizon (one episode per epoch)
final_trajectories: null  # trajectories of the final state-density evaluation; null = num_trajectories
heatmap_bins: 40
checkpoint_every: 10      # epochs between checkpoints (cem / mepol)
resume: false
device: cpu
threads: 1

hydra:
  run:
    dir: outputs/cem/${hydra.job.override_dirname}
  sweep:
    dir: multirun/cem/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [resume, logger, threads]
