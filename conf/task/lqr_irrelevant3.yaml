# A second regulator with irrelevant features: 3 state dims seen through 20
# random mixtures, and a 3-D random walk through 12 more, another mixing matrix. As control
# succeeds, the state's variance shrinks below the walk's, and a reducer that keeps only the
# largest-variance directions drops what the controller needs (docs/method.md, "Dimension rules").
defaults:
  - lqr
  - _self_

state_dim: 3
action_dim: 3
mixing_seed: 7
irrelevant_dim: 3
irrelevant_features: 12
walk_std: 0.1
