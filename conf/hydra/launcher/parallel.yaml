# One job per core, each in its own process (each job's torch gets one thread). A job killed by
# the OS (out of memory, a segfault) fails alone: its reason goes into its folder's error.txt and
# the other jobs run on (rwdr.launcher).
#   python -m rwdr.train -m hydra/launcher=parallel seed=0,1,2,3
_target_: hydra_plugins.rwdr_launcher.ProcessLauncher
n_jobs: null   # jobs at a time; null: one per core this process may use
