# @package _global_
# Fig. 4 method "ppo": TorchRL PPO on the raw features (docs/method.md, "Baselines").
defaults:
  - override /reducer: none
  - override /baseline: ppo

method: ppo
