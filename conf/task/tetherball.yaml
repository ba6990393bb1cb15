# @package _global_
# Robot tetherball (paper Sec. IV-B; docs/method.md, "Tetherball"): contextual episodic REPS on a public MuJoCo game
# (envs/tetherball). One step = one turn: observation = the 20-variable context, action = the 24
# DMP weights. This preset also sets the paper's learner values for the task (algo, policy, eval);
# command-line overrides still win.
defaults:
  - /task/base_tetherball@task
  - _self_

task:
  name: tetherball
  episodes: 50            # new turns per iteration (paper)
  horizon: 1              # one step per turn
  keep_episodes: 450      # REPS fits on the last 450 turns (paper)
  # The first refit waits until the window is full: at iteration 1 the 50 turns' weights have an
  # effective sample size of ~17 for a 24 x (1 + n) mean map and a 24 x 24 Sigma, and that refit
  # lost the imitation start (0.90 -> 0.4-0.6 returned). Waiting costs no extra turns.
  min_window: ${task.keep_episodes}
  standardize: true       # contexts standardised (start distribution's mean and std) before
  standardize_samples: 2000   # the reducers: uncentred rwPCA of raw contexts kept 1-3 dims
  demonstrations: 20      # imitation start: 20 demos in random contexts (paper)
  exploration: 0.5        # initial std = this x the demos' per-weight std (rwdr; not in the paper)
  nthread: 2              # mujoco.rollout threads
  params: {}              # TetherballParams overrides, e.g. {n_links: 16}

algo:
  epsilon: 0.9            # KL bound (paper)
  time_features: false    # one-step episodes: V is a function of the context only

policy:
  covariance: full        # pi(theta | s) = N(k + K phi~(s), Sigma), full Sigma (paper)
  init_std: 1.0           # replaced by the imitation start
  # relative ridge of the weighted ML fits: the imitation start's mean controller returned 70%
  # of 200 noise-free turns at 1e-8 and 90% at 1e-3 (20 demos for 21 coefficients per weight)
  ridge: 1.0e-3

reducer:
  pretrain_samples: 10000 # pre_pca: PCA on 10,000 contexts (paper)
  # pca and rwpca keep the dimensions the controller reads (docs/method.md, "Dimension rules"):
  # with the threshold rule the first refit (20 -> 9 dims) could not express the imitation
  # controller (trust region infeasible, KL 3.1) and its return rate fell 0.885 -> 0.80 (seed 0);
  # with this rule it kept 15 dims and 0.885. kpca takes threshold or monotone.
  dims_rule: controller

iterations: 100
eval:
  episodes: 200           # noise-free turns per evaluation
  every: 5
