"""rwdr: REPS / RWR with return-weighted dimensionality reduction (Parisi et al., IROS 2017).

Outside Hydra:

    >>> import torch
    >>> from rwdr import REPS, ReturnWeightedPCA
    >>> phi = torch.randn(500, 3) @ torch.randn(3, 20)        # 500 samples of 20 features, rank 3
    >>> returns = phi[:, 0] + 0.1 * torch.randn(500)
    >>> result = REPS(epsilon=1.0).solve(returns)             # contextual episodic dual, no context
    >>> result["weights"].shape, round(result["kl"].item(), 3)
    (torch.Size([500]), 1.0)
    >>> reducer = ReturnWeightedPCA(explained_variance=0.99).fit(phi, result["weights"])
    >>> reducer(phi).shape[1] == reducer.n_components <= 3
    True
"""

import os
import warnings

from rwdr import startup

startup.install()  # python -m rwdr.train: a signal during the imports below is one line

# before torchrl is imported (every rwdr module imports this package first): no INFO lines, and
# no deprecation note for the weight updater that TorchRL's Collector creates itself
os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
warnings.filterwarnings("ignore", category=DeprecationWarning, message=r"Creating .*WeightUpdater")

import rwdr.envs  # noqa: E402,F401  (registers rwdr/PixelWorld-v0 and rwdr/Tetherball-v0)
from rwdr.api import FitResult, fit  # noqa: E402  (the command line's run, from Python)
from rwdr.objectives import REPS, RWR, make_algorithm  # noqa: E402
from rwdr.policies import LinearGaussianHead, controller_kl, gaussian_kl, make_policy  # noqa: E402
from rwdr.reducers import (  # noqa: E402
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
    "FitResult",
    "Identity",
    "KernelRWPCA",
    "LinearGaussianHead",
    "PrePCA",
    "ReturnWeightedPCA",
    "controller_kl",
    "fit",
    "gaussian_kl",
    "make_algorithm",
    "make_policy",
    "make_reducer",
]
