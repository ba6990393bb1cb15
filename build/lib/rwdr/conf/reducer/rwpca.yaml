# Return-weighted PCA (paper Sec. III-B): eigenproblem Cov(D Phi) T = lambda T, D = diag(d).
defaults:
  - base_reducer
  - _self_

name: rwpca
explained_variance: 0.99   # paper
# threshold (the paper) | monotone | controller (docs/method.md "Dimension rules"). threshold:
# rwPCA's refits stay in the trust region on pixelworld (docs/method.md, "Defaults");
# task=tetherball sets controller.
dims_rule: threshold
weighting: rows            # rows: the paper's Cov(D Phi) | cov: weighted covariance
