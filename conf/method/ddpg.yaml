# @package _global_
# Fig. 4 method "ddpg": TorchRL DDPG on the raw features (SPEC §4).
defaults:
  - override /reducer: none
  - override /baseline: ddpg

method: ddpg
