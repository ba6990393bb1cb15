# Relative Entropy Policy Search, step-based (paper Eqs. 4-6).
defaults:
  - base_algo
  - _self_

name: reps
epsilon: 1.0               # KL bound (paper, pixelworld)
advantage: return_to_go    # return_to_go (mips sREPS, default: SPEC §5) | bellman (paper Eq. 5)
ridge: 1.0e-3              # on v, standardised features (SPEC §5)
standardize: true
time_features: true
max_iter: 500
