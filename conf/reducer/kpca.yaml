# Return-weighted kernel PCA: K_d = D K, RBF kernel, median-heuristic bandwidth, M landmarks
# (landmarks, bandwidth: conf/reducer/base_values.yaml).
defaults:
  - base_values
  - _self_

name: kpca
explained_variance: 0.99
dims_rule: threshold
