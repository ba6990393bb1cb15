"""Dimensionality reducers phi -> phi~ (paper Sec. III-B), as torch ``nn.Module``s.

Every reducer has the same interface:

* ``fit(features [N, m], weights [N] | None, returns [N] | None) -> self``: refit on a batch.
  ``weights`` are the REPS/RWR sample weights d (any positive scale; ``None`` = uniform);
  ``returns`` is only read by :class:`CMISelector`.
* ``forward(features [..., m]) -> [..., n]``.
* ``n_features`` (m) and ``n_components`` (n).

All fitted state lives in registered buffers, so ``state_dict``/``load_state_dict`` round-trip
(buffers are resized on load when the stored n differs) and ``.to(device, dtype)`` works. Before
the first fit every reducer is the identity, ``n_components == n_features`` (Algorithm 1:
"Initialize phi~ <- phi"). ``n_features`` may be omitted: it is then taken from the first fit.

Eigen-decompositions run in float64; outputs have the input's floating dtype.

Modules: ``base`` (checks, covariances, the eigenproblem and dimension rules, the identity),
``pca`` (PCA, rwPCA, pre-PCA), ``kernel`` (kernel rwPCA), ``cmi`` (the CMI selector), with its
information estimators (``information``, ``sparse_information``) and greedy selection (``cmim``);
this package adds :class:`Standardized` and the factory :func:`make_reducer`, and re-exports the
rest.
"""

from __future__ import annotations

import inspect

import torch
from torch import Tensor, nn

from rwdr.linalg import as_float64, fix_signs, gram_matrix
from rwdr.reducers.base import (
    STANDARDIZE_MIN_STD,
    WEIGHTINGS,
    Identity,
    _Reducer,
    row_weighted_covariance,
    sample_covariance,
    sorted_eigh,
    streamed_covariance,
    weighted_covariance,
    weighted_mean,
)
from rwdr.reducers.cmi import CMISelector
from rwdr.reducers.cmim import cmim_select
from rwdr.reducers.dims_rules import (
    CONTROLLER_DIMS_RULES,
    CONTROLLER_GRAM_JITTER,
    CONTROLLER_UNION_RIDGE,
    DIMS_RULES,
    basis_around,
    carried_shares,
    chi2_quantile,
    controller_dims,
    controller_reads_nothing,
    controller_share_dims,
    controller_union_directions,
    count_components,
    explained_variance_ratios,
    response_statistics,
    responsive_directions,
    significant_directions,
    significant_refit,
)
from rwdr.reducers.information import (
    ConditionalInformationTable,
    conditional_mutual_information_from_counts,
    marginal_information,
    mutual_information_from_counts,
    quantile_bin_codes,
    uniform_bin_codes,
)
from rwdr.reducers.kernel import (
    KernelRWPCA,
    interpolated_median,
    median_bandwidth,
    rbf_kernel,
    squared_distances,
)
from rwdr.reducers.pca import PCA, PrePCA, ReturnWeightedPCA

__all__ = [
    "CONTROLLER_DIMS_RULES",
    "CONTROLLER_GRAM_JITTER",
    "CONTROLLER_UNION_RIDGE",
    "DIMS_RULES",
    "REDUCERS",
    "STANDARDIZE_MIN_STD",
    "WEIGHTINGS",
    "CMISelector",
    "ConditionalInformationTable",
    "Identity",
    "KernelRWPCA",
    "PCA",
    "PrePCA",
    "ReturnWeightedPCA",
    "Standardized",
    "basis_around",
    "chi2_quantile",
    "cmim_select",
    "conditional_mutual_information_from_counts",
    "carried_shares",
    "controller_dims",
    "controller_reads_nothing",
    "controller_share_dims",
    "controller_union_directions",
    "count_components",
    "explained_variance_ratios",
    "fix_signs",
    "gram_matrix",
    "interpolated_median",
    "make_reducer",
    "marginal_information",
    "response_statistics",
    "responsive_directions",
    "significant_directions",
    "significant_refit",
    "median_bandwidth",
    "mutual_information_from_counts",
    "quantile_bin_codes",
    "rbf_kernel",
    "row_weighted_covariance",
    "sample_covariance",
    "sorted_eigh",
    "squared_distances",
    "streamed_covariance",
    "uniform_bin_codes",
    "weighted_covariance",
    "weighted_mean",
]


# --------------------------------------------------------------------------------------------
# Factory.
# --------------------------------------------------------------------------------------------


class Standardized(_Reducer):
    """``inner`` applied to standardised features (phi - loc) / scale, with loc and scale fixed.

    Contexts mix units and offsets (joint angles, heights of 1-2 m, a quaternion's w near 1);
    uncentred rwPCA of such rows puts almost all its variance in the directions of their means.
    Standardising first is the convention (docs/method.md, "Contexts"). ``loc`` and ``scale`` are
    buffers (the checkpoint keeps them); a feature with no spread keeps scale 1.

    >>> import torch
    >>> from rwdr.reducers import PCA, Standardized
    >>> sample = torch.randn(500, 3) * torch.tensor([1.0, 100.0, 0.0]) + 5.0
    >>> reducer = Standardized.from_sample(PCA(explained_variance=0.99), sample)
    >>> reducer.scale.tolist()[2], reducer.fit(sample).n_components
    (1.0, 2)
    """

    def __init__(self, inner: nn.Module, loc: Tensor, scale: Tensor):
        super().__init__()
        self.inner = inner
        self.register_buffer("loc", loc.detach().clone())
        self.register_buffer("scale", scale.detach().clone())

    @classmethod
    def from_sample(cls, inner: nn.Module, sample: Tensor) -> Standardized:
        sample = as_float64(sample)
        loc, std = sample.mean(0), sample.std(0, correction=0)
        scale = torch.where(std > STANDARDIZE_MIN_STD * std.max().clamp_min(1e-300), std, 1.0)
        return cls(inner, loc.to(torch.float32), scale.to(torch.float32))

    @property
    def n_features(self) -> int | None:
        return self.loc.shape[0]

    @property
    def n_components(self) -> int | None:
        return self.inner.n_components

    @property
    def dims_rule(self) -> str | None:
        return getattr(self.inner, "dims_rule", None)

    @property
    def holds_selection(self) -> bool:
        return getattr(self.inner, "holds_selection", False)

    @property
    def refit_significance(self) -> float | None:
        return getattr(self.inner, "refit_significance", None)

    @property
    def refit_significance_unit(self) -> str:
        return getattr(self.inner, "refit_significance_unit", "step")

    @property
    def response_significance(self) -> float | None:
        return getattr(self.inner, "response_significance", None)

    def standardize(self, features: Tensor) -> Tensor:
        self._check_input_width(features)
        features = self._as_floating(features, self.loc)
        return (features - self.loc.to(features.dtype)) / self.scale.to(features.dtype)

    def fit(self, features: Tensor, weights: Tensor | None = None, returns=None, **kwargs):
        self.inner.fit(self.standardize(features), weights, returns=returns, **kwargs)
        return self

    def forward(self, features: Tensor) -> Tensor:
        return self.inner(self.standardize(features))

    def affine_map(self) -> tuple[Tensor, Tensor] | None:
        inner = getattr(self.inner, "affine_map", lambda: None)()
        if inner is None:
            return None
        A, b = (t.to(torch.float64) for t in inner)
        scale, loc = self.scale.to(torch.float64), self.loc.to(torch.float64)
        return A / scale[:, None], b - (loc / scale) @ A

    def pretrain_streamed(self, chunks) -> Standardized:
        """pre_pca's pretraining, on the standardised chunks."""
        self.inner.pretrain_streamed(self.standardize(chunk) for chunk in chunks)
        return self


REDUCERS = {
    "none": Identity,
    "pca": PCA,
    "rwpca": ReturnWeightedPCA,
    "kpca": KernelRWPCA,
    "pre_pca": PrePCA,
    "cmi": CMISelector,
}


def make_reducer(name: str, n_features: int | None, strict: bool = True, **options) -> nn.Module:
    """Build the reducer ``name`` (one of ``none pca rwpca kpca pre_pca cmi``).

    ``options`` go to the class's constructor (e.g. ``explained_variance``, ``weighting``,
    ``dims_rule``, ``landmarks``, ``k``). With ``strict`` an option the class does not take is
    a TypeError; ``strict=False`` drops such options, so one flat reducer config (all
    reducers' fields) can be passed whole.

    >>> from rwdr.reducers import make_reducer
    >>> make_reducer("rwpca", 441, weighting="cov").n_components
    441
    >>> make_reducer("none", 441, strict=False, weighting="cov", k=None).n_components
    441
    """
    if name not in REDUCERS:
        raise ValueError(f"reducer name must be one of {', '.join(REDUCERS)}; got {name!r}")
    cls = REDUCERS[name]
    if not strict:
        accepted = inspect.signature(cls.__init__).parameters
        options = {key: value for key, value in options.items() if key in accepted}
    return cls(n_features, **options)
