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
# L-BFGS rounds of the dual: up to max_iter iterations each, then a restart (fresh history,
# exact eta; after a round that ran out of its max_iter iterations or int(1.25 max_iter) + 1
# evaluations, whitened with the Hessian at the current weights when recondition) while the
# dual still falls, up to max_restarts times (docs/method.md, "Weights": why these values).
max_iter: 100
max_restarts: 5
recondition: true
