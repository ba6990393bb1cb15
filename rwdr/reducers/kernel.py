"""Return-weighted kernel PCA on landmark samples (``reducer=kpca``)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from rwdr.ranges import check_value
from rwdr.reducers.base import BANDWIDTH, LANDMARKS, _require_finite
from rwdr.reducers.dims_rules import CONTROLLER_DIMS_RULES
from rwdr.reducers.pca import ReturnWeightedPCA

# --------------------------------------------------------------------------------------------
# Kernel rwPCA.
# --------------------------------------------------------------------------------------------


def squared_distances(x: Tensor, y: Tensor) -> Tensor:
    """|x_i - y_j|^2 for x [N, m], y [M, m]; centred on y's mean to limit cancellation."""
    centre = y.mean(dim=0)
    x, y = x - centre, y - centre
    dist = (x * x).sum(-1)[:, None] + (y * y).sum(-1)[None, :] - 2 * x @ y.T
    return dist.clamp(min=0.0)


def median_bandwidth(
    squared_dist: Tensor, fallback: float, duplicate_tolerance: float = 1e-6
) -> float:
    """Median heuristic: the median of the pairwise distances between distinct points.

    Pairs closer than ``duplicate_tolerance`` times the largest distance count as duplicates
    (repeated states would otherwise drive the median, hence h, to 0); ``fallback`` when all
    points coincide.
    """
    rows, cols = torch.triu_indices(*squared_dist.shape, offset=1, device=squared_dist.device)
    distances = squared_dist[rows, cols].sqrt()
    if distances.numel() == 0 or distances.max() <= 0:
        return fallback
    distances = distances[distances > duplicate_tolerance * distances.max()]
    return float(interpolated_median(distances)) if distances.numel() else fallback


def interpolated_median(values: Tensor) -> Tensor:
    """Median that averages the two middle values of an even count (as numpy does);
    ``torch.median`` returns the lower one, and ``torch.quantile`` caps the input size."""
    ordered = values.flatten().sort().values
    middle = (ordered.numel() - 1) / 2
    return (ordered[math.floor(middle)] + ordered[math.ceil(middle)]) / 2


def rbf_kernel(squared_dist: Tensor, bandwidth: float | Tensor) -> Tensor:
    """k(x, y) = exp(-|x - y|^2 / (2 h^2))."""
    return torch.exp(-squared_dist / (2 * bandwidth**2))


class KernelRWPCA(ReturnWeightedPCA):
    """Return-weighted kernel PCA (paper Sec. III-B, ``reducer=kpca``).

    M landmarks (a random subset of at most ``landmarks`` batch samples, drawn with a
    ``torch.Generator`` seeded by ``seed`` at every fit, so a fit is a deterministic function
    of its batch) define the kernel map z(x) = [k(x, l_1), ..., k(x, l_M)], RBF kernel
    k(x, y) = exp(-|x - y|^2 / (2 h^2)), h by the median heuristic of the landmarks' pairwise
    distances when ``bandwidth`` is None. K [M, M] is the landmarks' kernel matrix; with the
    landmarks' weights, K_d = D K and Cov(K_d) T = lambda T (``weighting="rows"``, the paper;
    ``"cov"`` = weighted covariance of K's rows). phi~(x) = T_n^T (z(x) - mu), mu the mean of
    K's rows (weighted mean for ``"cov"``). New states are projected through z.

    Buffers add ``landmarks`` [M, m] and ``bandwidth`` (scalar).

    >>> import torch
    >>> from rwdr.reducers import KernelRWPCA
    >>> _ = torch.manual_seed(0)
    >>> reducer = KernelRWPCA(explained_variance=0.9, landmarks=50).fit(torch.randn(200, 4))
    >>> reducer(torch.randn(7, 4)).shape == (7, reducer.n_components)
    True
    """

    def __init__(
        self,
        n_features: int | None = None,
        explained_variance: float = 0.99,
        landmarks: int = 1000,
        bandwidth: float | None = None,
        weighting: str = "rows",
        dims_rule: str = "threshold",
        max_components: int | None = None,
        seed: int = 0,
        eigenvalue_tolerance: float = 1e-10,
        fallback_bandwidth: float = 1.0,
        controller_kl: float = 0.1,
        dims_patience: int = 3,
    ):
        super().__init__(
            n_features,
            explained_variance,
            weighting,
            dims_rule,
            max_components,
            eigenvalue_tolerance,
            controller_kl=controller_kl,
            dims_patience=dims_patience,
        )
        if dims_rule in CONTROLLER_DIMS_RULES:  # its eigenproblem's rows are landmarks
            raise ValueError(f"dims_rule={dims_rule!r} is for pca and rwpca, not kpca")
        self.max_landmarks = check_value(LANDMARKS, "landmarks", landmarks)
        check_value(BANDWIDTH, "bandwidth", bandwidth)
        self.fixed_bandwidth = None if bandwidth is None else float(bandwidth)
        self.seed = int(seed)
        self.fallback_bandwidth = float(fallback_bandwidth)
        self.register_buffer("landmarks", torch.zeros(0, n_features or 0))
        self.register_buffer("bandwidth", torch.tensor(self.fixed_bandwidth or 0.0))

    @property
    def n_features(self) -> int | None:
        return self.landmarks.shape[1] or None

    @property
    def n_components(self) -> int | None:
        return self.components.shape[1] if self.landmarks.shape[0] else self.n_features

    def _choose_landmarks(self, n_samples: int, device) -> Tensor:
        generator = torch.Generator().manual_seed(self.seed)
        order = torch.randperm(n_samples, generator=generator)
        return order[: min(self.max_landmarks, n_samples)].to(device)

    def _lift_for_fit(self, features: Tensor, weights: Tensor | None):
        _require_finite(features)  # inf would reach the bandwidth before the covariance check
        chosen = self._choose_landmarks(features.shape[0], features.device)
        landmarks = features[chosen]
        distances = squared_distances(landmarks, landmarks)
        if self.fixed_bandwidth is None:
            bandwidth = median_bandwidth(distances, self.fallback_bandwidth)
        else:
            bandwidth = self.fixed_bandwidth
        state = {"landmarks": landmarks, "bandwidth": torch.tensor(bandwidth, dtype=torch.float64)}
        return rbf_kernel(distances, bandwidth), self._landmark_weights(weights, chosen), state

    @staticmethod
    def _landmark_weights(weights: Tensor | None, chosen: Tensor) -> Tensor | None:
        """The landmarks' weights, rescaled to mean 1; uniform (None) when they are all zero
        (peaked weights whose few heavy samples were not drawn), which is plain kernel PCA."""
        if weights is None:
            return None
        chosen_weights = weights[chosen]
        total = chosen_weights.sum()
        return chosen_weights / (total / chosen.shape[0]) if total > 0 else None

    def _lift(self, features: Tensor) -> Tensor:
        if not self.landmarks.shape[0]:  # not fitted: the identity
            return features
        landmarks = self.landmarks.to(features.dtype)
        flat = features.reshape(-1, features.shape[-1])
        kernel = rbf_kernel(squared_distances(flat, landmarks), self.bandwidth.to(features.dtype))
        return kernel.reshape(*features.shape[:-1], landmarks.shape[0])
