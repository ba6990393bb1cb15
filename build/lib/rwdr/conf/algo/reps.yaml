# Relative Entropy Policy Search, step-based (paper Eqs. 4-6).
defaults:
  - base_algo
  - _self_

name: reps
epsilon: 1.0               # KL bound (paper, pixelworld)
advantage: return_to_go    # return_to_go (mips sREPS, default: docs/method.md, "Hazards") | bellman (paper Eq. 5)
ridge: 1.0e-3              # on v, standardised features (docs/method.md, "Hazards")
standardize: true
time_features: true
# How the dual is minimised (rwdr.objectives.DualSolverOptions; its other fields keep their
# defaults): L-BFGS rounds of up to max_iter iterations, restarted while the dual still falls,
# up to max_restarts times (docs/method.md, "Weights": why these values).
solver:
  max_iter: 100
  max_restarts: 5
  recondition: true
