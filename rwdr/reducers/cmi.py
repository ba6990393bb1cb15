"""Filter feature selection by conditional mutual information with the return (``reducer=cmi``)."""

from __future__ import annotations

import torch
from torch import Tensor

from rwdr.linalg import as_float64
from rwdr.ranges import POSITIVE_INTEGER, Number, check_value
from rwdr.reducers.base import (
    BINS,
    CONTROLLER_KL,
    EXPLAINED_VARIANCE,
    FEATURES_KEPT,
    N_FEATURES,
    _check_features,
    _check_sample_vector,
    _check_weights,
    _Reducer,
    _require_finite,
    count_components,
    sample_covariance,
    sorted_eigh,
)
from rwdr.reducers.cmim import cmim_select, single_intra_op_thread
from rwdr.reducers.information import (
    mutual_information_from_counts,
    quantile_bin_codes,
    uniform_bin_codes,
)
from rwdr.reducers.sparse_information import SparseCodes, SparseConditionalInformation

# The estimators (information), the sparse counts (sparse_information) and the selection (cmim)
# have their own modules; this one is the reducer. The names tests/test_cmi.py reads here stay.
__all__ = [
    "CMISelector",
    "SparseCodes",
    "SparseConditionalInformation",
    "cmim_select",
    "mutual_information_from_counts",
    "uniform_bin_codes",
]

# the return's discretisation (a constructor argument only; None: as many bins as the features)
TARGET_BINS = Number(low=1, integer=True, none="bins")


def _column_range(features: Tensor) -> tuple[Tensor, Tensor]:
    """Column minima and maxima of CPU ``features`` [N, m], which must be finite (a NaN or an
    inf reaches them). numpy's reductions over rows were ~10x faster than torch's here."""
    values = features.numpy()
    low, high = torch.from_numpy(values.min(axis=0)), torch.from_numpy(values.max(axis=0))
    _require_finite(low, high)
    return low, high


class CMISelector(_Reducer):
    """Filter feature selection by conditional mutual information (``reducer=cmi``).

    Greedy CMIM (Fleuret 2004) between each discretised feature and the discretised target:
    the ``returns`` passed to ``fit`` if given, else the ``weights``. Features get ``bins``
    equal-width bins over their batch range (pixels take few distinct values); the target gets
    ``target_bins`` equal-frequency bins (returns and weights are skewed). Constant features
    carry zero information and are picked last. forward = features[..., selected] - mean
    (``center=True``, mean of the selected features on the fit batch) or without the shift.

    ``k`` = number of features kept; ``None`` = the number of components PCA keeps for
    ``explained_variance`` on the first fit's batch (the paper matched pre-PCA's dimension),
    kept for later fits. Buffers: ``selected`` [k + held], ``mean``, ``marginal_information``
    [m] (I(X_j; Y) in nats per feature), ``fitted``, ``n_held``. Every ``fit`` reselects. The
    greedy search runs on the CPU, on one thread (see :func:`single_intra_op_thread`), from the
    entries off each pixel's background (:class:`SparseCodes`): a pixelworld batch (N=20000,
    m=441, k=251) takes ~0.2 s per fit here, ~20x less than counting every sample of every pair,
    with the same selection (experiments/bench_cmi.py).

    Held features (docs/method.md, "Trust-region refit"): a re-selection that drops features the
    controller reads leaves no point of the trust region's path within its bound (the old mean map
    cannot be expressed on the new features). When ``fit`` gets ``controller_means`` (the old
    controller's whitened means on the batch, ``rwdr.trust_region.whitened_means``; the refit passes
    them when its trust region is on), the previously selected features that CMIM dropped (every
    feature before the first fit) stay in the selection, after the ``k`` chosen ones, until the
    controller no longer needs them: a held feature is dropped (cheapest first) only while the old
    means, regressed on the features that remain, leave a KL of at most ``controller_kl``
    (:meth:`_held_features`), which is then the trust region's start, so the refit stays feasible.
    Without ``controller_means`` a fit is the paper's plain re-selection.

    >>> import torch
    >>> from rwdr.reducers import CMISelector
    >>> _ = torch.manual_seed(0)
    >>> phi = torch.randn(1000, 6)
    >>> returns = 3 * phi[:, 4] + 0.1 * torch.randn(1000)
    >>> CMISelector(k=1).fit(phi, returns=returns).selected.tolist()
    [4]
    """

    holds_selection = True  # fit takes controller_means: rwdr.refit passes them (trust region)

    def __init__(
        self,
        n_features: int | None = None,
        k: int | None = None,
        bins: int = 8,
        target_bins: int | None = None,
        center: bool = True,
        explained_variance: float = 0.99,
        candidates_per_round: int = 16,
        eigenvalue_tolerance: float = 1e-10,
        controller_kl: float = 0.1,
    ):
        super().__init__()
        n_features = check_value(N_FEATURES, "n_features", n_features)
        self.k = check_value(FEATURES_KEPT, "k", k)
        if self.k is not None and n_features is not None and self.k > n_features:
            raise ValueError(f"k must be at most n_features={n_features}; got {k}")
        self.bins = check_value(BINS, "bins", bins)
        self.target_bins = check_value(TARGET_BINS, "target_bins", target_bins) or self.bins
        self.center = bool(center)
        self.explained_variance_threshold = float(
            check_value(EXPLAINED_VARIANCE, "explained_variance", explained_variance)
        )
        self.candidates_per_round = check_value(
            POSITIVE_INTEGER, "candidates_per_round", candidates_per_round
        )
        self.eigenvalue_tolerance = float(eigenvalue_tolerance)
        self.controller_kl = float(check_value(CONTROLLER_KL, "controller_kl", controller_kl))
        size = n_features or 0
        self.register_buffer("selected", torch.arange(size))
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("marginal_information", torch.zeros(size))
        self.register_buffer("fitted", torch.tensor(False))
        self.register_buffer("n_held", torch.tensor(0))  # the last entries of ``selected``

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints from before held features had none
        state_dict.setdefault(prefix + "n_held", torch.tensor(0))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def n_features(self) -> int | None:
        return self.marginal_information.shape[0] or None

    @property
    def n_components(self) -> int | None:
        return self.selected.shape[0] or None

    def _number_to_select(self, features: Tensor) -> int:
        if self.k is not None:
            if self.k > features.shape[1]:
                raise ValueError(f"k must be at most n_features={features.shape[1]}; got {self.k}")
            return self.k
        if bool(self.fitted):
            return self.selected.shape[0] - int(self.n_held)
        eigenvalues, _ = sorted_eigh(sample_covariance(as_float64(features)))
        return count_components(
            eigenvalues, self.explained_variance_threshold, self.eigenvalue_tolerance
        )

    def _target(self, weights, returns, n_samples, device) -> Tensor:
        if returns is not None:
            return _check_sample_vector("returns", returns, n_samples, device)
        if weights is not None:
            return _check_weights(weights, n_samples, device)
        raise ValueError("CMISelector.fit needs returns or weights to select features against")

    def _codes(self, features: Tensor) -> SparseCodes | Tensor:
        """SparseCodes, or dense [m, N] codes when most values are off their reference (as
        continuous features are). float64 only where the arithmetic needs it (codes, mean):
        a float64 copy of the whole batch would cost more than the selection."""
        on_cpu = features.cpu()
        if on_cpu.dtype not in (torch.float32, torch.float64):
            on_cpu = as_float64(on_cpu)
        codes = SparseCodes.from_features(on_cpu, self.bins)
        if codes is not None:
            return codes
        _column_range(on_cpu)  # the finiteness check
        return uniform_bin_codes(as_float64(on_cpu), self.bins).T.contiguous()

    @torch.no_grad()
    def fit(
        self,
        features: Tensor,
        weights: Tensor | None = None,
        returns: Tensor | None = None,
        controller_means: Tensor | None = None,
    ):
        features = _check_features(features, self.n_features, check_finite=False, float64=False)
        with single_intra_op_thread():
            codes = self._codes(features)  # raises on NaN or inf, before any target error
        target = self._target(weights, returns, features.shape[0], features.device)
        k = self._number_to_select(features)
        target_codes = quantile_bin_codes(target, self.target_bins).cpu()
        with single_intra_op_thread():
            selected, marginal = cmim_select(
                codes, target_codes, k, self.bins, self.target_bins, self.candidates_per_round
            )
        held = torch.zeros(0, dtype=selected.dtype)
        if controller_means is not None:  # unfitted, the selection is every feature
            held = self._held_features(features, selected, controller_means)
        selected = torch.cat([selected, held])
        chosen = features.index_select(1, selected.to(features.device))  # = features[:, selected]
        self._store("mean", as_float64(chosen).mean(dim=0))
        self._store("selected", selected)
        self._store("marginal_information", marginal)
        self._store("fitted", torch.tensor(True))
        self._store("n_held", torch.tensor(held.shape[0]))
        return self

    def _held_features(self, features: Tensor, chosen: Tensor, controller_means: Tensor) -> Tensor:
        """The previous selection's features outside ``chosen`` that stay selected (input
        indices, in their previous order).

        The KL of expressing the old controller on a set T of features is the trust region's
        start: ``0.5 mean_x |W(x) - c - B z_T(x)|^2`` minimised over (c, B), W the old
        controller's whitened means [N, a] (``controller_means``), z the centred features
        (least squares with uniform weights, as ``rwdr.trust_region.project_controller``). It is
        0 with every old feature in T. The candidates are dropped one by one, the one whose
        removal alone costs least first, while the KL stays within ``controller_kl``.
        """
        chosen_set = set(chosen.tolist())
        previous = self.selected if bool(self.fitted) else torch.arange(features.shape[1])
        candidates = [j for j in previous.tolist() if j not in chosen_set]
        if not candidates:
            return torch.zeros(0, dtype=chosen.dtype)
        W = as_float64(controller_means).to(features.device)
        W = W - W.mean(0)
        columns = torch.cat(
            [chosen, torch.tensor(candidates, dtype=chosen.dtype, device=chosen.device)]
        )
        Z = as_float64(features.index_select(1, columns.to(features.device)))
        Z = Z - Z.mean(0)
        n = Z.shape[0]
        gram, cross, total = Z.T @ Z / n, Z.T @ W / n, float(W.pow(2).sum()) / n
        jitter = 1e-12 * float(gram.diagonal().sum().clamp_min(1e-300)) / gram.shape[0]

        def kl(positions: list[int]) -> float:
            if not positions:
                return 0.5 * total
            index = torch.tensor(positions, device=gram.device)
            eye = torch.eye(len(positions), dtype=gram.dtype, device=gram.device)
            g = gram[index][:, index] + jitter * eye
            b = cross[index]
            explained = float((b * torch.linalg.solve(g, b)).sum())
            return 0.5 * max(total - explained, 0.0)

        keep = list(range(columns.shape[0]))
        first = len(chosen)
        if kl(keep[:first]) <= self.controller_kl:  # the chosen ones carry it: hold nothing
            return torch.zeros(0, dtype=chosen.dtype)
        cost = {p: kl([q for q in keep if q != p]) for p in range(first, len(keep))}
        for position in sorted(cost, key=lambda p: (cost[p], p)):
            trial = [q for q in keep if q != position]
            if kl(trial) <= self.controller_kl:
                keep = trial
        return columns[[q for q in keep if q >= first]].to(chosen.dtype)

    def forward(self, features: Tensor) -> Tensor:
        if self.n_features is None:  # never fitted, width unknown: the identity
            return features
        self._check_input_width(features)
        features = self._as_floating(features, self.mean)
        chosen = features[..., self.selected]
        return chosen - self.mean.to(chosen.dtype) if self.center else chosen

    def affine_map(self) -> tuple[Tensor, Tensor] | None:
        if self.n_features is None:
            return None
        selection = torch.eye(self.n_features, dtype=self.mean.dtype, device=self.mean.device)
        selection = selection[:, self.selected]
        return selection, -self.mean if self.center else torch.zeros_like(self.mean)

    def extra_repr(self) -> str:
        return f"n_features={self.n_features}, k={self.n_components}, bins={self.bins}"
