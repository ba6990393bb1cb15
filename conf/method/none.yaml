# @package _global_
# Fig. 4 method "none": REPS with reducer=none (SPEC §4).
defaults:
  - override /reducer: none
  - override /baseline: none

method: none
