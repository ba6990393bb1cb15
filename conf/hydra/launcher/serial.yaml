# The default multirun launcher: one job at a time, each in its own process, so that a job
# killed by the OS fails alone, as with hydra/launcher=parallel (rwdr.launcher). Hydra's own
# in-process launcher stays available as hydra/launcher=basic.
_target_: hydra_plugins.rwdr_launcher.ProcessLauncher
n_jobs: 1
