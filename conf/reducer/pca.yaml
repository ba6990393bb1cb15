# PCA on each iteration's batch, uniform weights.
defaults:
  - base_reducer
  - _self_

name: pca
explained_variance: 0.99   # paper
dims_rule: threshold       # threshold | monotone (never below the previous n; SPEC §5)
