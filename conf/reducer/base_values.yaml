# The value of each reducer.* key that a reducer=<name> option does not set itself: every option
# starts from these (its own file sets name, explained_variance, dims_rule and what differs), so
# each value is written once. Not an option (base_*): pick one of the others.
defaults:
  - base_reducer
  - _self_

controller_kl_fraction: 0.1  # dims_rule=controller: the kept subspace moves the controller by at most this x kl_bound
controller_share: 0.95       # dims_rule=share, union: of the controller's whitened mean variance kept
refit_share: null            # dims_rule=union_refit: of the new refit's whitened mean variance kept; null: controller_share
refit_significance: null     # dims_rule=union_refit: the new refit only in its directions significant at this level (Wald, HC0); null: all
refit_significance_unit: step # dims_rule=union_refit: what the test counts as one independent sample: step (HC0) | episode (cluster-robust)
dims_patience: 3             # dims_rule=hysteresis: refits in a row asking for fewer dims before n falls
leading_share: null          # dims_rule=union, union_refit: n never below the fewest leading components carrying this share of the controller's (and refit's) whitened mean variance; null: off
refit_gate: false            # dims_rule=union_refit with leading_share: the refit adds its directions only where the threshold's leading n carry less than leading_share of it
refit_while_below: null      # dims_rule=union_refit: the refit adds its directions only while the old controller's whitened mean variance is below this fraction of the refit's; null: always
refit_reads_at_most: null    # dims_rule=union_refit: neither refit gate opens where the refit's whitened mean variance exceeds this multiple of the old controller's, once that reads something; null: no bound
response_significance: null  # pca, rwpca: also keep the directions outside the kept ones along which the features respond to the exploration noise at this level (chi^2 test, exact for any distractor process; lost on the regulators, docs/method.md "Dimension rules"); null: off
response_lags: 5             # response_significance: the steps ahead whose response its test sums
fall_patience: 1             # dims_rule=union, union_refit: the same before the threshold's n falls, to the most asked in that run (1: at once)
full_until_controller: false # controller, share, union: no reduction while the controller reads no feature (K = 0)
max_components: null         # null: no cap
weighting: rows              # rwpca: rows (the paper's Cov(D Phi)) | cov (weighted covariance)
landmarks: 1000              # kpca: M landmarks
bandwidth: null              # kpca: null = median heuristic
pretrain_samples: 0          # pre_pca: samples of the initial controller (0: one batch's steps; conf/reducer/pre_pca.yaml sets the paper's)
k: null                      # cmi: features kept; null = the dimension PCA finds on the first batch (paper: 256 on pixelworld)
bins: 8                      # cmi: discretisation of features and return
