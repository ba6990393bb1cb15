# PCA on each iteration's batch, uniform weights.
defaults:
  - base_reducer
  - _self_

name: pca
explained_variance: 0.99   # paper
# threshold (the paper) | monotone (n never falls) | controller (n never below what carries the
# controller; docs/method.md "Dimension rules"). controller: on pixelworld (5 seeds, 50
# iterations, trust region on) the threshold rule cut one seed from 150 to 19 dims and 0
# deliveries; final delivery 0.78 +- 0.39 (threshold), 0.87 +- 0.12 (monotone), 0.93 +- 0.09
# (controller, 193 dims). README, "Issue 12 on pixelworld".
dims_rule: controller
