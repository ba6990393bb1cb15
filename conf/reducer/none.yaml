# No reduction: phi~ = phi (the paper's "vanilla").
defaults:
  - base_values
  - _self_

name: none
explained_variance: 0.99
dims_rule: threshold
