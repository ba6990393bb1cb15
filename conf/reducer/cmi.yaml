# Filter feature selection by conditional mutual information with the return (greedy CMIM),
# refit each iteration (paper Sec. IV); k and bins: conf/reducer/base_values.yaml.
defaults:
  - base_values
  - _self_

name: cmi
explained_variance: 0.99   # only used to pick k when k is null
dims_rule: threshold
