hydra:
  run:
    dir: .
  sweep:
    dir: /work/main/benchmarks/results/runs/table_3_1_reduced
    subdir: ${row}/seed${seed}
  launcher:
    _target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
    n_jobs: 1
    backend: null
    prefer: processes
    require: null
    verbose: 0
    timeout: null
    pre_dispatch: 2*n_jobs
    batch_size: auto
    temp_folder: null
    max_nbytes: null
    mmap_mode: r
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    root:
      level: ERROR
    disable_existing_loggers: true
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks: {}
  output_subdir: null
  overrides:
    hydra:
    - hydra/launcher=joblib
    - hydra.sweep.dir=/work/main/benchmarks/results/runs/table_3_1_reduced
    - hydra.launcher.n_jobs=1
    - hydra.mode=MULTIRUN
    task:
    - job=true
    - seed=0,1,2
    - row=wcsac_gs_0.1
    - table=3.1
    - env=static
    - scale=reduced
    - threads=1
    - resume=true
    - extra_rows=false
    - scales.reduced.seeds=3
    - scales.reduced.frames=40000
    - scales.reduced.epochs=20
    - scales.reduced.steps_per_epoch=15000
    - scales.reduced.onpolicy_num_envs=1
    - scales.reduced.eval_episodes=100
    - scales.reduced.overrides.wcsac=[]
    - scales.reduced.overrides.iqn=[]
    - scales.reduced.overrides.onpolicy=[]
    - scales.reduced.overrides.all=[]
  job:
    name: paper_tables
    chdir: null
    override_dirname: env=static,extra_rows=false,job=true,resume=true,row=wcsac_gs_0.1,scale=reduced,scales.reduced.epochs=20,scales.reduced.eval_episodes=100,scales.reduced.frames=40000,scales.reduced.onpolicy_num_envs=1,scales.reduced.overrides.all=[],scales.reduced.overrides.iqn=[],scales.reduced.overrides.onpolicy=[],scales.reduced.overrides.wcsac=[],scales.reduced.seeds=3,scales.reduced.steps_per_epoch=15000,seed=0,1,2,table=3.1,threads=1
    id: ???
    num: ???
    config_name: paper_tables
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/main/conf/paper_tables
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: disabled
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: joblib
      hydra/output: default
  verbose: false
table: 3.1
env: static
scale: reduced
seeds: null
rows: null
extra_rows: false
launcher: joblib
n_jobs: 1
launcher_overrides: []
sweep_dir: null
report_dir: null
aggregate_only: false
resume: true
threads: 1
python: null
job: true
row: wcsac_gs_0.1
seed: 0
scales:
  paper:
    note: The text's budget.
    seeds: null
    frames: null
    epochs: null
    steps_per_epoch: 30000
    onpolicy_num_envs: 1
    eval_episodes: 100
    overrides:
      wcsac: []
      iqn: []
      onpolicy: []
      all: []
  reduced:
    note: 'Chosen from frames per CPU-second measured first on this machine (StaticEnv,
      one thread, default schedule: SAC 41, WCSAC-GS 33, WCSAC-IQN 31, PPO-Lag 194,
      CPO 199, start-up and a 10-episode evaluation included): Table 3.1''s 15 off-policy
      runs x 40 000 frames (~5 CPU-h) + 3 CPO runs x 300 000 frames (~1.3 CPU-h) +
      the evaluations, about 6 CPU-hours, i.e. about 3 h with n_jobs=2 on 2 free cores.
      That is 1.3 % of the text''s 3 000 000 frames for the off-policy rows and 10
      % for CPO.'
    seeds: 3
    frames: 40000
    epochs: 20
    steps_per_epoch: 15000
    onpolicy_num_envs: 1
    eval_episodes: 100
    overrides:
      wcsac: []
      iqn: []
      onpolicy: []
      all: []
  smoke:
    note: A check that every row runs end to end; the numbers mean nothing at this
      budget.
    seeds: 2
    frames: 1000
    epochs: 2
    steps_per_epoch: 2000
    onpolicy_num_envs: 1
    eval_episodes: 10
    overrides:
      wcsac: []
      iqn: []
      onpolicy: []
      all: []
  test:
    note: The CI check (tiny networks, 50-step episodes); the numbers mean nothing.
    seeds: 1
    frames: 150
    epochs: 1
    steps_per_epoch: 200
    onpolicy_num_envs: 2
    eval_episodes: 4
    overrides:
      wcsac:
      - schedule.frames_per_batch=50
      - schedule.updates_per_batch=2
      - schedule.batch_size=16
      - schedule.init_random_frames=50
      - schedule.update_after=50
      - schedule.log_every=50
      - schedule.checkpoint_every=100
      - network.hidden_sizes=[8,8]
      iqn:
      - critic.num_quantiles=4
      - critic.num_target_quantiles=4
      - critic.num_cvar_quantiles=4
      onpolicy:
      - algo.hidden_sizes=[8,8]
      - algo.train_v_iters=2
      all:
      - env.overrides.max_episode_steps=50
      - env.eval_num_envs=2
