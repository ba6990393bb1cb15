# @package _global_
# Fig. 4 method "pre_pca": REPS with reducer=pre_pca (SPEC §4).
defaults:
  - override /reducer: pre_pca
  - override /baseline: none

method: pre_pca
