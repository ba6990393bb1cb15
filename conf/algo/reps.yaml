# Relative Entropy Policy Search, step-based (paper Eqs. 4-6). Its other keys (advantage, ridge,
# standardize, time_features) are in conf/algo/base_values.yaml; algo.solver.* (L-BFGS rounds of
# up to max_iter iterations, restarted while the dual still falls, up to max_restarts times)
# keeps rwdr.objectives.DualSolverOptions' defaults (docs/method.md, "Weights": why these values).
defaults:
  - base_values
  - _self_

name: reps
epsilon: 1.0               # KL bound (paper, pixelworld)
