# Return-weighted PCA (paper Sec. III-B): eigenproblem Cov(D Phi) T = lambda T, D = diag(d).
# weighting (rows, the paper's, or cov): conf/reducer/base_values.yaml.
defaults:
  - base_values
  - _self_

name: rwpca
explained_variance: 0.99   # paper
# threshold (the paper) | monotone | controller (docs/method.md "Dimension rules"). threshold:
# rwPCA's refits stay in the trust region on pixelworld (docs/method.md, "Defaults");
# task=tetherball sets controller.
dims_rule: threshold
