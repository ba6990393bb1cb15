# PCA fitted once, before learning, on samples of the initial controller; then frozen.
defaults:
  - base_values
  - _self_

name: pre_pca
explained_variance: 0.99
dims_rule: threshold
pretrain_samples: 500000   # pixelworld (the paper; tetherball: 10,000)
