"""Sample weights for REPS and RWR (paper Sec. III-A, Eqs. 4-6), as pure functions and TorchRL
loss modules.

* :mod:`rwdr.objectives.equations`: the paper's equations as pure functions (the advantage
  forms, Eq. 5, the dual, Eq. 6, the weights, Eq. 4) and RWR's weights;
* :mod:`rwdr.objectives.dual_solver`: :func:`solve_reps_dual`, the engine that minimises the
  dual, and its :class:`DualSolverOptions`;
* :mod:`rwdr.objectives.losses`: the TorchRL loss modules :class:`REPS` and :class:`RWR`.

Examples:
    >>> import torch
    >>> out = REPS(epsilon=0.5).solve(torch.linspace(0.0, 1.0, 50))
    >>> bool(out["skipped"]), abs(out["kl"].item() - 0.5) < 5e-4
    (False, True)
    >>> out["weights"].shape
    torch.Size([50])
"""

from rwdr.objectives.dual_solver import (
    DualSolverOptions,
    FeatureScaling,
    fit_feature_scaling,
    solve_reps_dual,
)
from rwdr.objectives.equations import (
    DTYPE,
    AffineAdvantage,
    bellman_error,
    bellman_error_terms,
    effective_sample_size,
    episodic_advantage,
    episodic_advantage_terms,
    reps_dual,
    reps_weights,
    return_to_go_advantage,
    return_to_go_advantage_terms,
    rwr_weights,
    sample_kl,
)
from rwdr.objectives.losses import ADVANTAGES, ALGORITHMS, REPS, RWR, make_algorithm

__all__ = [
    "ADVANTAGES",
    "DTYPE",
    "AffineAdvantage",
    "DualSolverOptions",
    "FeatureScaling",
    "REPS",
    "RWR",
    "ALGORITHMS",
    "bellman_error",
    "bellman_error_terms",
    "effective_sample_size",
    "episodic_advantage",
    "episodic_advantage_terms",
    "fit_feature_scaling",
    "make_algorithm",
    "reps_dual",
    "reps_weights",
    "return_to_go_advantage",
    "return_to_go_advantage_terms",
    "rwr_weights",
    "sample_kl",
    "solve_reps_dual",
]
