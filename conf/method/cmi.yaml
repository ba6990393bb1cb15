# @package _global_
# Fig. 4 method "cmi": REPS with reducer=cmi (SPEC §4).
defaults:
  - override /reducer: cmi
  - override /baseline: none

method: cmi
