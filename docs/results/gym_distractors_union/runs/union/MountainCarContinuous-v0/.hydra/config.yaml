task:
  name: gym
  episodes: 10
  horizon: null
  distractors:
    dims: 60
    kind: random_walk
    scale: 1.0
    rotate: false
    rotation_seed: 0
    min_period: 20.0
    max_period: 200.0
  refit_episodes: complete
  id: MountainCarContinuous-v0
  kwargs: {}
  standardize: true
  standardize_samples: 0
reducer:
  name: rwpca
  explained_variance: 0.99
  dims_rule: union
  controller_kl_fraction: 0.1
  controller_share: 0.95
  dims_patience: 3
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
  name: none
  actor_lr: 0.0001
  critic_lr: 0.001
  critic_weight_decay: 0.01
  gamma: 0.99
  tau: 0.001
  batch_size: 64
  buffer_size: 1000000
  hidden:
  - 400
  - 300
  ou_theta: 0.15
  ou_sigma: 0.2
  updates_per_step: 1.0
  warmup_steps: 0
  compact_observations: auto
  fused_adam: true
  flush_denormal: true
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
trials: 5
device: cpu
threads: 1
iterations: 50
kl_stop: 0.1
stop_on_convergence: false
method: custom
skip_finished: true
resume: true
