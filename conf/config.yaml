# rwdr: REPS / RWR with return-weighted dimensionality reduction (Parisi et al., IROS 2017).
#   python -m rwdr.train task=pixelworld reducer=rwpca algo=reps seed=0
# Groups: task (pixelworld gym lqr tetherball), reducer (none pca rwpca kpca pre_pca cmi), algo (reps rwr),
# baseline (none ddpg ppo), method (Fig. 4 presets). Every constant is here or in a group file, never in code.
defaults:
  - base_config
  - _self_
  - reducer: rwpca
  - algo: reps
  - baseline: none
  - task: pixelworld   # last: a task may set other groups' values (tetherball: algo.epsilon)
  # rwdr prints its few lines to stderr and writes its results to files: no empty train.log
  - override hydra/job_logging: stdout
  # multirun: each job in its own process, so that one killed by the OS fails alone (rwdr.launcher)
  - override hydra/launcher: serial

seed: 0
# trials=K: seeds seed .. seed+K-1 in lockstep in one process, one env of K x episodes rows; each
# trial writes <run dir>/seed=<s>/ as a single run writes its folder (docs/method.md, "Trials in lockstep")
trials: 1
device: cpu            # cpu | cuda[:N]
# torch CPU threads: per-step ops gain nothing from more, and OpenMP threads stall on a shared
# machine (docs/method.md, "Defaults"). Sweeps run one job per core.
threads: 1
iterations: 50         # at most (fewer with stop_on_convergence)
kl_stop: 0.1           # docs/method.md, Algorithm 1 step 7: KL(pi_new || pi_old) averaged over the batch's states
# Off by default: the controller KL is small long before the return stops climbing
# (docs/method.md, "Defaults").
stop_on_convergence: false
skip_finished: false   # sweeps: a run folder with summary.json is not run again
resume: false          # continue from the run folder's checkpoint.pt (written every iteration)

policy:
  covariance: diag     # pixelworld: diagonal (paper)
  init_std: 1.0        # zero mean, identity covariance (paper)
  ridge: 1.0e-8        # weighted least squares, relative to the trace
  min_std: 1.0e-6
  # Trust-region refit (docs/method.md): the weighted-ML refit is moved back towards the old
  # controller until the mean KL(new || old) over the batch's states is at most kl_bound.
  # false: the paper's plain refit (REPS bounds only its sample weights).
  trust_region: true
  kl_bound: ${algo.epsilon}
  max_entropy_drop: null   # nats per iteration (MORE's entropy bound); null: off
  projection_ridge: 1.0e-10  # old controller regressed on the new features, relative ridge
  # joint: one step along the path for the mean and Sigma; mean_first: the mean's own step
  # within kl_bound, then Sigma's within what is left (and max_entropy_drop)
  step_split: joint

eval:
  episodes: 1000       # noise-free controller (paper)
  every: 5             # iterations; the last one is always evaluated
  at_start: true       # row 0 of metrics.csv: the start controller, before any refit

log:
  tensorboard: true
  components_every: 5  # leading components as images (image tasks) at every evaluation, and also every this many iterations (0: evaluations only)
  components_shown: 8
  video_every: 2        # image tasks: one noise-free evaluation episode as a TensorBoard filmstrip every 2nd evaluation (0: off)
  video_frames: 16
  progress: true

hydra:
  # Hydra's record of the job (config.yaml, hydra.yaml, overrides.yaml) is written here first
  # and moved to .hydra/ once the run starts writing its outputs (rwdr.runfolder): a refused
  # resume or skip leaves the folder's .hydra/ as it was
  output_subdir: .hydra.staged
  callbacks:
    # before any job of a multirun: two jobs in one folder, or one outside the sweep folder, refused
    sweep_checks:
      _target_: rwdr.launcher.SweepChecks
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [seed, trials, resume, skip_finished, log.progress]
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${task.name}_${reducer.name}_${algo.name}_s${seed}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    # <the overrides>/seed=<k>, e.g. reducer=pca/seed=0; with trials=K <the overrides>/seeds=<k>-<k+K-1>
    # (rwdr.launcher.job_subdir)
    subdir: ${rwdr_job_subdir:${hydra.job.override_dirname},${seed},${trials}}
