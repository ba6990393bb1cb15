# @package _global_
# Fig. 4 method "ppo": TorchRL PPO on the raw features (docs/method.md, "Baselines"), with the
# literature's Adam step size (conf/baseline/ppo.yaml: 3e-4). The one stated sweep of it on
# pixelworld (1e-4, 3e-4, 1e-3; seed 0; docs/results/ppo_lr/): 1e-3 led to iteration 38 and
# then collapsed (an update of approximate KL 55 at iteration 39), so it is not taken.
defaults:
  - override /reducer: none
  - override /baseline: ppo

method: ppo
