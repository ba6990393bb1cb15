# Reward-weighted regression (mips RUN_RWR): d = exp(beta (Q - max Q) / (max Q - min Q)).
defaults:
  - base_algo
  - _self_

name: rwr
epsilon: 1.0               # unused by RWR (kept so sweeps can share overrides)
beta: 10.0
