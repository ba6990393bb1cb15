# Return-weighted PCA (paper Sec. III-B): eigenproblem Cov(D Phi) T = lambda T, D = diag(d).
defaults:
  - base_reducer
  - _self_

name: rwpca
explained_variance: 0.99   # paper
# threshold (the paper) | monotone | controller (docs/method.md "Dimension rules"). threshold:
# on pixelworld (5 seeds, 50 iterations) its refits never left the trust region, and it ended
# at 1.00 +- 0.00 delivery with 59 dims; controller ended at 0.96 +- 0.04 with 233 dims (its
# worst late evaluation was higher: 0.94 against 0.86). task=tetherball sets controller.
dims_rule: threshold
weighting: rows            # rows: the paper's Cov(D Phi) | cov: weighted covariance
