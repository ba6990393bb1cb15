# @package _global_
# Robot tetherball (paper Sec. IV-B; docs/method.md, "Tetherball"): contextual episodic REPS on a public MuJoCo game
# (envs/tetherball). One step = one turn: observation = the 20-variable context, action = the 24
# DMP weights. This preset also sets the paper's learner values for the task (algo, policy, eval);
# command-line overrides still win.
defaults:
  - /task/base_tetherball@task
  - /task/distractors/default@task.distractors
  - _self_

task:
  name: tetherball
  episodes: 50            # new turns per iteration (paper)
  horizon: 1              # one step per turn
  refit_episodes: complete  # every turn is one complete episode
  keep_episodes: 450      # REPS fits on the last 450 turns (paper)
  # The first refit waits until the window is full: 50 turns are too few effective samples for
  # a 24 x (1 + n) mean map and a 24 x 24 Sigma (docs/method.md, "Defaults"). No extra turns.
  min_window: ${task.keep_episodes}
  standardize: true       # contexts standardised (start distribution's mean and std) before
  standardize_samples: 2000   # the reducers: uncentred rwPCA of raw contexts kept 1-3 dims
  demonstrations: 20      # imitation start: 20 demos in random contexts (paper)
  exploration: 0.5        # initial std = this x the demos' per-weight std (rwdr; not in the paper)
  nthread: 2              # mujoco.rollout threads
  # the controller's basis: linear (the 20 context variables) | quadratic (+ the 210 products of
  # the standardised context) | rbf (+ 100 Gaussian bumps); rwdr/envs/context_features.py
  context_features: linear
  # K opponent-state variables appended to the context that move but never enter the turn
  # (an opponent arm's joints, velocities and paddle; rwdr/envs/tetherball/opponent.py)
  context_distractors: 0
  # N > 0: an N x N grey render of the ball seen from the robot appended to the context
  # (needs MuJoCo's offscreen renderer: MUJOCO_GL=egl on a headless machine)
  context_image: 0
  params: {}              # TetherballParams overrides, e.g. {n_links: 16}

algo:
  epsilon: 0.9            # KL bound (paper)
  time_features: false    # one-step episodes: V is a function of the context only

policy:
  covariance: full        # pi(theta | s) = N(k + K phi~(s), Sigma), full Sigma (paper)
  init_std: 1.0           # replaced by the imitation start
  # relative ridge of the weighted ML fits: 20 demos for 21 coefficients per weight need more
  # than pixelworld's 1e-8 (docs/method.md, "Defaults")
  ridge: 1.0e-3

reducer:
  pretrain_samples: 10000 # pre_pca: PCA on 10,000 contexts (paper)
  # pca and rwpca keep the dimensions the controller reads (docs/method.md, "Dimension rules"
  # and "Defaults"); kpca takes threshold or monotone.
  dims_rule: controller

iterations: 100
log:
  # turns drawn through MuJoCo's renderer need an OpenGL context (headless: MUJOCO_GL=egl);
  # off by default, log.video_every=2 draws every second evaluation's turn
  video_every: 0
eval:
  episodes: 200           # noise-free turns per evaluation
  every: 5
