# @package _global_
# Fig. 4 method "cmi": REPS with reducer=cmi (docs/method.md, "Baselines").
defaults:
  - override /reducer: cmi
  - override /baseline: none

method: cmi
