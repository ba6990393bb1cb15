# Local parallel jobs through joblib, one per core (each job's torch gets one thread):
#   python -m rwdr.train -m hydra/launcher=parallel seed=0,1,2,3
defaults:
  - joblib

n_jobs: -1
