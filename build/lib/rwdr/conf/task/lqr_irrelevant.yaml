# The LQR of task=lqr whose features also show an unrelated process: a 2-D random walk through
# 10 random mixtures (envs/lqr.py). As control succeeds, the state's variance shrinks below the
# walk's, and a reducer that keeps only the largest-variance directions drops what the
# controller needs (docs/method.md, "Dimension rules").
defaults:
  - lqr
  - _self_

irrelevant_dim: 2
irrelevant_features: 10
walk_std: 0.1
