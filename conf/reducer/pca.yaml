# PCA on each iteration's batch, uniform weights.
defaults:
  - base_values
  - _self_

name: pca
explained_variance: 0.99   # paper
# threshold (the paper) | monotone (n never falls) | controller (n never below what carries the
# controller; docs/method.md "Dimension rules"). controller: uniform PCA's threshold cut can
# drop what the controller reads (docs/method.md, "Defaults").
dims_rule: controller
