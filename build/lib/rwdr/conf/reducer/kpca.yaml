# Return-weighted kernel PCA: K_d = D K, RBF kernel, median-heuristic bandwidth, M landmarks.
defaults:
  - base_reducer
  - _self_

name: kpca
explained_variance: 0.99
dims_rule: threshold
landmarks: 1000
bandwidth: null            # null = median heuristic
