# @package _global_
# Fig. 4 method "pca": REPS with reducer=pca (SPEC §4).
defaults:
  - override /reducer: pca
  - override /baseline: none

method: pca
