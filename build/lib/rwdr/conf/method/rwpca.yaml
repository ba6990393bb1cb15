# @package _global_
# Fig. 4 method "rwpca": REPS with reducer=rwpca (docs/method.md, "Baselines").
defaults:
  - override /reducer: rwpca
  - override /baseline: none

method: rwpca
