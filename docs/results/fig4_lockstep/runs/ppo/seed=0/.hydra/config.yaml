task:
  name: pixelworld
  episodes: 25
  horizon: 1000
  distractors:
    dims: 0
    kind: random_walk
    scale: 1.0
    rotate: false
    rotation_seed: 0
    min_period: 20.0
    max_period: 200.0
  refit_episodes: first
  coin:
  - 0.2
  - 0.1
  goal:
  - 0.9
  - 0.8
  reach_radius: 0.1
  wall_y: 0.5
  hole_width: 0.2
  hole_speed: 0.025
  max_speed: 0.05
  start_margin: 0.1
  cell_size: 0.05
  grid_size: 21
  pickup_reward: 1.0
  delivery_reward: 1.0
  penalty: 1.0
  background_value: 0.0
  wall_value: -10.0
  agent_value: -5.0
  goal_value: 10.0
  coin_value: 20.0
  pixel_noise: 0.0
reducer:
  name: none
  explained_variance: 0.99
  dims_rule: threshold
  controller_kl_fraction: 0.1
  controller_share: 0.95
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
  episodes: 1000
  every: 5
  at_start: true
log:
  tensorboard: true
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
