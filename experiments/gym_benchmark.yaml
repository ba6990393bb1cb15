# Linear-Gaussian REPS on Gymnasium's continuous control, with and without distractors
# (experiments/gym_benchmark.py; README, "Beyond the paper: Gymnasium's continuous
# control"). Every env gets the same budget per iteration and the same number of iterations;
# a run's env steps are episodes x horizon x iterations (the horizon is the env's own
# max_episode_steps), plus one batch for the observation statistics (task.standardize).
seeds: 5                      # trials in lockstep, seeds 0-4 (one process per method)
methods: [none, pca, rwpca]   # REPS with these reducers (+method= presets)
# Deep baselines on the same env steps, one job per seed (PPO does not run trials in lockstep);
# only with `run --deep` (make reproduce-gym GYM_ARGS=--deep): about 10-25 s an iteration of
# 10,000 frames on one core here (10 epochs of 64-frame Adam steps), so several times the REPS
# benchmark's cost (issue 25; docs/results/gym_benchmark/README.md).
deep_methods: [ppo]
episodes: 10                  # per iteration
iterations: 50
eval_episodes: 10             # noise-free, every eval_every iterations and at the start
eval_every: 5
settings:                     # name -> extra overrides
  clean: []
  distractors: ["task.distractors.dims=60"]   # 60 irrelevant features of the default kind
envs:
  - Pendulum-v1
  - MountainCarContinuous-v0
  - InvertedPendulum-v5
  - InvertedDoublePendulum-v5
  - Reacher-v5
  - Swimmer-v5
  - HalfCheetah-v5
  - Hopper-v5
# Published results of static linear policies: ARS (Mania, Guy, Recht 2018), on the -v1 MuJoCo
# envs of its time (other dynamics and step costs than -v5, so a guide, not a like-for-like
# number): the reward thresholds of its Table 1 (taken from earlier work) and the largest
# average return its Table 2 reports for any ARS variant.
references:
  Swimmer-v5: {ars_threshold: 325, ars_max: 366}
  Hopper-v5: {ars_threshold: 3120, ars_max: 3909}
  HalfCheetah-v5: {ars_threshold: 3430, ars_max: 6722}
