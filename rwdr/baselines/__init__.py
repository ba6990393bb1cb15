"""The deep-RL baselines (docs/method.md, "Baselines"): DDPG and PPO on the raw features."""

# the entries of a collected batch that a deep baseline's update reads
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)
