hydra:
  run:
    dir: /work/wt/docs/results/gym_distractors_union/runs/union_refit@0.95:1.0:p1e-6:f0.5:gate:w0.8:m10/Hopper-v5
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${rwdr_job_subdir:${hydra.job.override_dirname},${seed},${trials}}
  launcher:
    _target_: hydra_plugins.rwdr_launcher.ProcessLauncher
    n_jobs: 1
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
    formatters:
      simple:
        format: '%(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    disable_existing_loggers: false
  env: {}
  mode: RUN
  searchpath: []
  callbacks:
    sweep_checks:
      _target_: rwdr.launcher.SweepChecks
  output_subdir: .hydra.staged
  overrides:
    hydra:
    - hydra.run.dir=/work/wt/docs/results/gym_distractors_union/runs/union_refit@0.95:1.0:p1e-6:f0.5:gate:w0.8:m10/Hopper-v5
    - hydra.mode=RUN
    task:
    - task=gym
    - task.id=Hopper-v5
    - reducer=rwpca
    - reducer.dims_rule=union_refit
    - reducer.controller_share=0.95
    - reducer.refit_significance=1e-6
    - reducer.refit_share=1.0
    - reducer.leading_share=0.5
    - reducer.refit_gate=true
    - reducer.refit_while_below=0.8
    - reducer.refit_reads_at_most=10
    - task.episodes=10
    - iterations=50
    - eval.episodes=10
    - eval.every=5
    - seed=0
    - trials=5
    - task.distractors.dims=60
    - threads=1
    - skip_finished=true
    - resume=true
    - log.progress=false
    - log.tensorboard=false
  job:
    name: train
    chdir: false
    override_dirname: eval.episodes=10,eval.every=5,iterations=50,log.tensorboard=false,reducer.controller_share=0.95,reducer.dims_rule=union_refit,reducer.leading_share=0.5,reducer.refit_gate=true,reducer.refit_reads_at_most=10,reducer.refit_share=1.0,reducer.refit_significance=1e-6,reducer.refit_while_below=0.8,reducer=rwpca,task.distractors.dims=60,task.episodes=10,task.id=Hopper-v5,task=gym,threads=1
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys:
        - seed
        - trials
        - resume
        - skip_finished
        - log.progress
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/wt
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/wt/conf
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/wt/docs/results/gym_distractors_union/runs/union_refit@0.95:1.0:p1e-6:f0.5:gate:w0.8:m10/Hopper-v5
    choices:
      task: gym
      baseline: none
      algo: reps
      reducer: rwpca
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: stdout
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: serial
      hydra/output: default
  verbose: false
