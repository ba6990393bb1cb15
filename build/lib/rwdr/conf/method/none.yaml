# @package _global_
# Fig. 4 method "none": REPS with reducer=none (docs/method.md, "Baselines").
defaults:
  - override /reducer: none
  - override /baseline: none

method: none
