# WCSAC / SAC-Lag (chapters 3-4). `python recipes/wcsac.py env=pointgoal critic=iqn alpha=0.5`
defaults:
  - env_overrides_open   # env.overrides.<setting>=value needs no + (torchrl_safe/training/hydra_support.py)
  - network: default
  - schedule: default
  - critic: expected
  - algo: sac_lag
  - logger: csv
  - env: spy_unimodal   # after network/schedule: an env config may set their defaults
  - _self_

alpha: 1.0            # risk level of the CVaR constraint, in (0, 1]; 1 = risk-neutral
cost_limit: null      # episode cost limit d; null = the env's default
seed: 0
seeds: null          # a list, e.g. [0,1,2,3,4]: train these runs in one process with one batched update,
                     # each in <run dir>/<overrides>-seed-<s>/ (as a multirun); alpha / cost_limit may then be lists
total_frames: 30000   # environment steps of training
eval_episodes: 1000   # episodes of the final risk-aware evaluation
resume: false         # continue from the last checkpoint in the run directory
device: cpu           # cpu; with seeds=[...] also cuda[:i]: the batched update runs there (collection stays on the CPU)
threads: 1            # torch intra-op threads per run (sweeps run several runs at once)

hydra:
  run:
    dir: outputs/wcsac/${run_name:${hydra.job.override_dirname}}
  sweep:
    dir: multirun/wcsac/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${run_name:${hydra.job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "__"
        exclude_keys: [resume, eval_episodes, logger, threads]
