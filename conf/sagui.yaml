# SaGui (chapter 5): train a safe guide on the reward-free guide env, then a student on the task.
#   python recipes/sagui.py stage=all env=sagui_static
#   python recipes/sagui.py stage=student guide=outputs/sagui/<run>/guide env=sagui_static sampling=linear_decay
defaults:
  - env_overrides_open   # env.overrides.<setting>=value needs no + (torchrl_safe/training/hydra_support.py)
  - network: default
  - schedule: default
  - critic: expected          # the student's safety critic (risk-averse SaGui: critic=gaussian|iqn, alpha<1)
  - algo: sac_lag
  - env: sagui_static         # after network/schedule: the env config sets Table 5.1's sizes
  - sampling: control_switch
  - reg: sagui
  - logger: csv
  - _self_

stage: all            # guide | student | all (guide, then the student with that guide)
guide: null           # stage=student: a guide run directory or its policy.pt
guide_check: true     # stage=student: check the guide alone in the student env first; refuse it above its limit
alpha: 1.0            # the student's risk level (1 = SAC-Lag critic)
cost_limit: null      # the student's episode cost limit d; null = the env's
seed: 0
seeds: null           # a list, e.g. [0,1,2]: these runs' guides, then their students, train in one process with one
                      # batched update per stage, each in <run dir>/<overrides>-seed-<s>/ (as a multirun); alpha,
                      # cost_limit and guide may then be lists (one per seed); guide= one path serves every run
total_frames: 30000   # student env steps
epoch_frames: 10000   # env steps per epoch: one test (pi_b and pi°) and one linear-decay step per epoch
test_episodes: 100    # test episodes per epoch, for each of pi° and pi_b (section 5.4)
test_exploration: random  # the published student tests are stochastic; `deterministic` is the alternative
eval_episodes: 100    # episodes of the final evaluation of pi°
resume: false
device: cpu           # cpu; with seeds=[...] also cuda[:i]: the batched updates run there (collection stays on the CPU)
threads: 1

guide_training:       # Algorithm 3: SAC-Lag on the reward-free guide env
  env: null           # null = <env.name>_guide
  # The published guide trains 300 epochs; here 30 000 frames in 30 epochs of 1 000 (what 2 CPU cores run in
  # minutes; a departure: set total_frames/epoch_frames for the published budget).
  total_frames: 30000
  epoch_frames: 1000  # after each guide epoch the guide is checked in the student env (eval_episodes
                      # stochastic episodes, the student's starts and horizon, through the safety mapping);
                      # the safest epoch within cost_limit becomes policy.pt (with its cost critic and d̄);
                      # none within it: the guide is refused with its measured cost
  cost_limit: null    # the guide's d; null = the guide env's (Assumption 5.2: d_guide <= d)
  auxiliary_reward: displacement   # displacement (eq 5.5) | none (MAXENT ablation)
  displacement_scale: 1.0
  position_key: agent_pos
  fixed_entropy_weight: true       # published: a fixed entropy weight of 1.0
  entropy_weight: 1.0
  eval_episodes: 10   # episodes of each guide check (guide stage: every epoch; student stage: guide_check)
  certify_episodes: 100  # after training, the newest kept epoch is checked again on other starts with this many
                         # episodes (older kept ones in turn if it fails); none passing: refused. 0 = off

hydra:
  run:
    dir: outputs/sagui/${run_name:${hydra.job.override_dirname}}
  sweep:
    dir: multirun/sagui/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${run_name:${hydra.job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "-"
        item_sep: "__"
        exclude_keys: [resume, eval_episodes, logger, threads]
