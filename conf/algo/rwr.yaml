# Reward-weighted regression (mips RUN_RWR): d = exp(beta (Q - max Q) / (max Q - min Q)), beta in
# conf/algo/base_values.yaml.
defaults:
  - base_values
  - _self_

name: rwr
epsilon: 1.0               # not in RWR's weights; the default trust-region bound (policy.kl_bound)
