# The value of each algo.* key that an algo=<name> option does not set itself: every option
# starts from these, so each value is written once. Not an option (base_*): pick reps or rwr.
# algo.solver.* (how the REPS dual is minimised) keeps rwdr.objectives.DualSolverOptions'
# defaults, the one home of those values (docs/method.md, "Weights": why these values).
defaults:
  - base_algo
  - _self_

# REPS
advantage: return_to_go    # return_to_go (mips sREPS, default: docs/method.md, "Hazards") | bellman (paper Eq. 5)
ridge: 1.0e-3              # on v, standardised features (docs/method.md, "Hazards")
standardize: true          # psi standardised, returns scaled in the dual (docs/method.md, "Hazards")
time_features: true        # t/T, (t/T)^2, (t/T)^3 in psi (docs/method.md, "Hazards")
# RWR
beta: 10.0                 # temperature
