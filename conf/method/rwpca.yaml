# @package _global_
# Fig. 4 method "rwpca": REPS with reducer=rwpca (SPEC §4).
defaults:
  - override /reducer: rwpca
  - override /baseline: none

method: rwpca
