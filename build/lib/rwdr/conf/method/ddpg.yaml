# @package _global_
# Fig. 4 method "ddpg": TorchRL DDPG on the raw features (docs/method.md, "Baselines").
defaults:
  - override /reducer: none
  - override /baseline: ddpg

method: ddpg
