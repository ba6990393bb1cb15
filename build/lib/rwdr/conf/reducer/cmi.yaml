# Filter feature selection by conditional mutual information with the return (greedy CMIM),
# refit each iteration (paper Sec. IV).
defaults:
  - base_reducer
  - _self_

name: cmi
explained_variance: 0.99   # only used to pick k when k is null
dims_rule: threshold
k: null                    # null = the dimension PCA finds on the first batch (paper: 256 on pixelworld)
bins: 8
