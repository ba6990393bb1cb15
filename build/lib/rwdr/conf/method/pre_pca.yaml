# @package _global_
# Fig. 4 method "pre_pca": REPS with reducer=pre_pca (docs/method.md, "Baselines").
defaults:
  - override /reducer: pre_pca
  - override /baseline: none

method: pre_pca
