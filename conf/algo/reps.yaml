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
# dual still falls, up to max_restarts times. Measured on two reducer=none pixelworld batches
# whose dual took 19 s and 28 s (2065 and 1997 iterations, never converged) with 500 x 6
# rounds and the uniform-weight whitening only: 1.8 s and 2.5 s (137 and 126 iterations,
# gradient 1e-8, the same dual to 1e-9 relative) with 100-iteration rounds and recondition.
max_iter: 100
max_restarts: 5
recondition: true
