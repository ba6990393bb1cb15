# Return-weighted PCA (paper Sec. III-B): eigenproblem Cov(D Phi) T = lambda T, D = diag(d).
defaults:
  - base_reducer
  - _self_

name: rwpca
explained_variance: 0.99   # paper
dims_rule: threshold       # threshold | monotone (never below the previous n; SPEC §5)
weighting: rows            # rows: the paper's Cov(D Phi) | cov: weighted covariance
