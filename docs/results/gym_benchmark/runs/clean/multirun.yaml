hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${task.name}_${reducer.name}_${algo.name}_s${seed}
  sweep:
    dir: /work/main/docs/results/gym_benchmark/runs/clean
    subdir: ${task.id}/${rwdr_job_subdir:${method},${seed},${trials}}
  launcher:
    _target_: hydra_plugins.rwdr_launcher.ProcessLauncher
    n_jobs: null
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
    - hydra.sweep.dir=/work/main/docs/results/gym_benchmark/runs/clean
    - hydra.sweep.subdir="${task.id}/${rwdr_job_subdir:${method},${seed},${trials}}"
    - hydra.mode=MULTIRUN
    task:
    - task=gym
    - task.id=Pendulum-v1
    - +method=ppo
    - task.episodes=10
    - iterations=50
    - eval.episodes=10
    - eval.every=5
    - seed=range(0,5)
    - trials=1
    - skip_finished=true
    - resume=true
    - log.progress=false
    - log.tensorboard=false
  job:
    name: train
    chdir: false
    override_dirname: +method=ppo,eval.episodes=10,eval.every=5,iterations=50,log.tensorboard=false,task.episodes=10,task.id=Pendulum-v1,task=gym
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
    output_dir: ???
    choices:
      method: ppo
      task: gym
      baseline: ppo
      algo: reps
      reducer: none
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
task:
  name: gym
  episodes: 10
  horizon: null
  distractors:
    dims: 0
    kind: random_walk
    scale: 1.0
    rotate: false
    rotation_seed: 0
    min_period: 20.0
    max_period: 200.0
  refit_episodes: complete
  id: Pendulum-v1
  kwargs: {}
  standardize: true
  standardize_samples: 0
reducer:
  name: none
  explained_variance: 0.99
  dims_rule: threshold
  controller_kl_fraction: 0.1
  controller_share: 0.95
  refit_share: null
  dims_patience: 3
  full_until_controller: false
  weighting: rows
  max_components: null
  landmarks: 1000
  bandwidth: null
  pretrain_samples: 0
  k: null
  bins: 8
algo:
  name: reps
  epsilon: 1.0
  advantage: return_to_go
  ridge: 0.001
  standardize: true
  time_features: true
  beta: 10.0
  solver:
    max_iter: 100
    max_restarts: 5
    tolerance_grad: 1.0e-09
    tolerance_change: 1.0e-14
    history_size: 100
    eta_min: 1.0e-10
    eta_max: 10000000000.0
    precondition: true
    recondition: true
    convergence_tol: 1.0e-06
    max_kl_violation: 0.1
baseline:
  name: ppo
  actor_lr: ???
  critic_lr: ???
  critic_weight_decay: ???
  gamma: 0.99
  tau: ???
  batch_size: ???
  buffer_size: ???
  hidden:
  - 64
  - 64
  ou_theta: ???
  ou_sigma: ???
  updates_per_step: ???
  warmup_steps: ???
  compact_observations: ???
  fused_adam: ???
  flush_denormal: ???
  lr: 0.0003
  adam_eps: 1.0e-05
  gae_lambda: 0.95
  clip_epsilon: 0.2
  epochs: 10
  minibatch_size: 64
  critic_coef: 0.25
  entropy_coef: 0.0
policy:
  covariance: diag
  init_std: 1.0
  ridge: 1.0e-08
  min_std: 1.0e-06
  trust_region: true
  kl_bound: ${algo.epsilon}
  max_entropy_drop: null
  projection_ridge: 1.0e-10
eval:
  episodes: 10
  every: 5
  at_start: true
log:
  tensorboard: false
  components_every: 5
  components_shown: 8
  video_every: 2
  video_frames: 16
  progress: false
seed: 0
trials: 1
device: cpu
threads: 1
iterations: 50
kl_stop: 0.1
stop_on_convergence: false
method: ppo
skip_finished: true
resume: true
