# @package _global_
# Fig. 4 method "ppo": TorchRL PPO on the raw features (docs/method.md, "Baselines").
defaults:
  - override /reducer: none
  - override /baseline: ppo

method: ppo
# The one stated sweep of PPO's Adam step size on pixelworld (1e-4, 3e-4, 1e-3; seed 0, 20
# iterations; docs/results/ppo_lr/): 1e-3 had the best noise-free return at every evaluation.
# baseline=ppo alone keeps the literature's 3e-4 (conf/baseline/ppo.yaml).
baseline:
  lr: 1.0e-3
