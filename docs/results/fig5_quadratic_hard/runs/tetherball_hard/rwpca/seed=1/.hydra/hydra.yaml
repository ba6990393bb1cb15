hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${task.name}_${reducer.name}_${algo.name}_s${seed}
  sweep:
    dir: outputs/fig5_quadratic_hard
    subdir: ${rwdr_job_subdir:${method},${seed},${trials}}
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
  mode: MULTIRUN
  searchpath: []
  callbacks:
    sweep_checks:
      _target_: rwdr.launcher.SweepChecks
  output_subdir: .hydra.staged
  overrides:
    hydra:
    - hydra/launcher=parallel
    - hydra.launcher.n_jobs=1
    - hydra.sweep.dir=outputs/fig5_quadratic_hard
    - hydra.sweep.subdir="${rwdr_job_subdir:${method},${seed},${trials}}"
    - hydra.mode=MULTIRUN
    task:
    - task=tetherball_hard
    - task.nthread=1
    - seed=0
    - trials=5
    - +method=rwpca
    - task.context_features=quadratic
    - eval.every=10
    - skip_finished=True
    - resume=True
    - log.progress=False
  job:
    name: train
    chdir: false
    override_dirname: +method=rwpca,eval.every=10,task.context_features=quadratic,task.nthread=1,task=tetherball_hard
    id: '0'
    num: 0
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
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/main/conf
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/outputs/fig5_quadratic_hard/rwpca/seeds=0-4
    choices:
      method: rwpca
      task: tetherball_hard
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
      hydra/launcher: parallel
      hydra/output: default
  verbose: false
