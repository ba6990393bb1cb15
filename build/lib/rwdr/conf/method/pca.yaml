# @package _global_
# Fig. 4 method "pca": REPS with reducer=pca (docs/method.md, "Baselines").
defaults:
  - override /reducer: pca
  - override /baseline: none

method: pca
