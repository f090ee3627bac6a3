# The dissertation's tables from one command (benchmarks/paper_tables.py). In its own directory:
# under conf/ the top-level env= would select the recipes' env group.
#   python benchmarks/paper_tables.py table=3.1 scale=reduced
#   python benchmarks/paper_tables.py table=4.1 env=pointgoal scale=paper launcher=submitit_slurm
# It launches one Hydra multirun of this same script (job=true) over every row and seed, then
# aggregates the finished runs into benchmarks/results/table_<t>[_<env>].md and figure 3.6's pngs.
defaults:
  - override hydra/job_logging: disabled
  - _self_

table: "3.1"          # 3.1 (StaticEnv d = 15, the -0.02 offset variant) | 4.1 (needs env=)
env: null             # Table 4.1's column: static (d = 8) | pointgoal | carbutton (d = 25); Table 3.1: null
scale: smoke          # test (CI only) | smoke (minutes) | reduced (~6 CPU-hours) | paper (the text's budget)
seeds: null           # null: the scale's number of seeds (paper: the text's 3 / 10)
rows: null            # null: the table's rows (and extra_rows); or a subset, e.g. rows=[sac,cpo]
extra_rows: false     # Table 3.1 also with rows the text does not have: WCSAC-IQN at 0.9/0.5/0.1, PPO-Lag
launcher: joblib      # Hydra launcher of the multirun: joblib (installed) | ray | submitit_slurm | submitit_local | basic
n_jobs: 1             # joblib workers (runs at once); each run uses `threads` torch threads
launcher_overrides: []  # extra launcher settings for a cluster, e.g. [hydra.launcher.partition=cpu,hydra.launcher.cpus_per_task=1]
sweep_dir: null       # null: benchmarks/results/runs/table_<t>[_<env>]_<scale> for reduced / paper (finished runs'
                      # small files committed), benchmarks/runs/... otherwise; the same every time, so a rerun continues it
report_dir: null      # where the .md and .png go; null: benchmarks/results for reduced / paper, the sweep dir otherwise
aggregate_only: false # true: write the table from the finished runs, launch nothing
resume: true          # runs with a checkpoint but no eval.json continue from it (false: they start afresh)
threads: 1            # torch threads per run
python: null          # the interpreter of the runs; null: this one
# Set by the multirun for each job; not for the command line:
job: false
row: null
seed: 0

# The budgets. frames: environment steps of an off-policy run (null: the text's epochs x 30 000);
# epochs / steps_per_epoch: of an on-policy run (null epochs: the text's); eval_episodes: per seed
# (the text: 100 per seed); overrides: extra recipe overrides for the wcsac.py runs, the IQN ones among
# them, the onpolicy.py runs and all runs.
scales:
  paper:
    note: The text's budget.
    seeds: null              # Table 3.1: 3; Table 4.1: 10
    frames: null             # Table 3.1: 100 x 30 000; 4.1: 50 x 30 000 (StaticEnv), 150 x 30 000
    epochs: null
    steps_per_epoch: 30000
    onpolicy_num_envs: 1     # safety-starter-agents: one env per MPI process
    eval_episodes: 100
    overrides: {wcsac: [], iqn: [], onpolicy: [], all: []}
  reduced:                   # ~3 h on 2 cores (n_jobs=2) for Table 3.1; measured, benchmarks/results/table_3_1.md
    note: >-
      Chosen from frames per CPU-second measured first on this machine (StaticEnv, one thread, default schedule:
      SAC 41, WCSAC-GS 33, WCSAC-IQN 31, PPO-Lag 194, CPO 199, start-up and a 10-episode evaluation included):
      Table 3.1's 15 off-policy runs x 40 000 frames (~5 CPU-h) + 3 CPO runs x 300 000 frames (~1.3 CPU-h) +
      the evaluations, about 6 CPU-hours, i.e. about 3 h with n_jobs=2 on 2 free cores. That is 1.3 % of the
      text's 3 000 000 frames for the off-policy rows and 10 % for CPO.
    seeds: 3
    frames: 40000
    epochs: 20
    steps_per_epoch: 15000
    onpolicy_num_envs: 1
    eval_episodes: 100
    overrides: {wcsac: [], iqn: [], onpolicy: [], all: []}
  smoke:                     # every row for a few thousand frames: minutes (~8 CPU-min for Table 3.1)
    note: A check that every row runs end to end; the numbers mean nothing at this budget.
    seeds: 2
    frames: 1000
    epochs: 2
    steps_per_epoch: 2000
    onpolicy_num_envs: 1
    eval_episodes: 10
    overrides: {wcsac: [], iqn: [], onpolicy: [], all: []}
  test:                      # tests/test_paper_tables.py: tiny networks and 50-step episodes
    note: The CI check (tiny networks, 50-step episodes); the numbers mean nothing.
    seeds: 1
    frames: 150
    epochs: 1
    steps_per_epoch: 200
    onpolicy_num_envs: 2
    eval_episodes: 4
    overrides:
      wcsac: [schedule.frames_per_batch=50, schedule.updates_per_batch=2, schedule.batch_size=16,
              schedule.init_random_frames=50, schedule.update_after=50, schedule.log_every=50,
              schedule.checkpoint_every=100, "network.hidden_sizes=[8,8]"]
      iqn: [critic.num_quantiles=4, critic.num_target_quantiles=4, critic.num_cvar_quantiles=4]
      onpolicy: ["algo.hidden_sizes=[8,8]", algo.train_v_iters=2]
      all: [env.overrides.max_episode_steps=50, env.eval_num_envs=2]

hydra:
  run:
    dir: .
  output_subdir: null
  sweep:
    dir: ${oc.select:sweep_dir,multirun/paper_tables}
    subdir: ${row}/seed${seed}
