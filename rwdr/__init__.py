"""rwdr: REPS / RWR with return-weighted dimensionality reduction (Parisi et al., IROS 2017).

Outside Hydra::

    from rwdr import ReturnWeightedPCA, REPS
    reducer = ReturnWeightedPCA(explained_variance=0.99).fit(phi, d)   # phi [N, m] -> [N, n]
    weights = REPS(epsilon=1.0).solve(returns)["weights"]
"""

from rwdr.objectives import REPS, RWR, make_algorithm
from rwdr.policies import LinearGaussianHead, controller_kl, gaussian_kl, make_policy
from rwdr.reducers import (
    PCA,
    CMISelector,
    Identity,
    KernelRWPCA,
    PrePCA,
    ReturnWeightedPCA,
    make_reducer,
)

__all__ = [
    "PCA",
    "REPS",
    "RWR",
    "CMISelector",
    "Identity",
    "KernelRWPCA",
    "LinearGaussianHead",
    "PrePCA",
    "ReturnWeightedPCA",
    "controller_kl",
    "gaussian_kl",
    "make_algorithm",
    "make_policy",
    "make_reducer",
]
