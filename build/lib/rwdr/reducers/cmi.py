"""Filter feature selection by conditional mutual information with the return (``reducer=cmi``)."""

from __future__ import annotations

import contextlib
import math

import torch
from torch import Tensor

from rwdr.reducers.base import (
    _check_features,
    _check_fraction,
    _check_positive_int,
    _check_sample_vector,
    _check_weights,
    _Reducer,
    count_components,
    sample_covariance,
    sorted_eigh,
)

# --------------------------------------------------------------------------------------------
# CMI feature selection.
# --------------------------------------------------------------------------------------------


def uniform_bin_codes(features: Tensor, bins: int) -> Tensor:
    """Per-column equal-width bins over [min, max] -> codes in [0, bins) (constant -> 0)."""
    low = features.min(dim=0).values
    span = features.max(dim=0).values - low
    span = torch.where(span > 0, span, torch.ones_like(span))
    return ((features - low) / span * bins).floor().clamp(0, bins - 1).to(torch.int64)


def quantile_bin_codes(values: Tensor, bins: int) -> Tensor:
    """Equal-frequency bins of a vector (ties share a bin) -> codes in [0, bins)."""
    inner = torch.linspace(0, 1, bins + 1, dtype=values.dtype, device=values.device)[1:-1]
    edges = torch.quantile(values, inner)
    return torch.bucketize(values.contiguous(), edges, right=True)


def mutual_information_from_counts(counts: Tensor) -> Tensor:
    """I(X; Y) in nats from joint counts [..., a, b] (plug-in estimate, 0 log 0 = 0)."""
    counts = counts.to(torch.float64)
    total = counts.sum(dim=(-2, -1), keepdim=True)
    marginal_x = counts.sum(dim=-1, keepdim=True)
    marginal_y = counts.sum(dim=-2, keepdim=True)
    ratio = counts * total / (marginal_x * marginal_y).clamp(min=1)
    terms = torch.where(counts > 0, counts * torch.log(ratio.clamp(min=1e-300)), 0.0)
    return (terms.sum(dim=(-2, -1)) / total[..., 0, 0]).clamp(min=0.0)


def conditional_mutual_information_from_counts(counts: Tensor) -> Tensor:
    """I(X; Y | Z) in nats from joint counts [..., a, b, c] (axes x, y, z)."""
    counts = counts.to(torch.float64)
    total = counts.sum(dim=(-3, -2, -1))
    count_z = counts.sum(dim=(-3, -2), keepdim=True)
    count_xz = counts.sum(dim=-2, keepdim=True)
    count_yz = counts.sum(dim=-3, keepdim=True)
    ratio = counts * count_z / (count_xz * count_yz).clamp(min=1)
    terms = torch.where(counts > 0, counts * torch.log(ratio.clamp(min=1e-300)), 0.0)
    return (terms.sum(dim=(-3, -2, -1)) / total).clamp(min=0.0)


def marginal_information(codes: Tensor, target: Tensor, bins: int, target_bins: int) -> Tensor:
    """I(X_j; Y) for every column j of ``codes`` [m, N] (one bincount for all columns)."""
    n_columns = codes.shape[0]
    cells = bins * target_bins
    offsets = torch.arange(n_columns, device=codes.device, dtype=codes.dtype)[:, None] * cells
    index = codes * target_bins + target[None, :].to(codes.dtype) + offsets
    counts = torch.bincount(index.reshape(-1), minlength=n_columns * cells)
    return mutual_information_from_counts(counts.reshape(n_columns, bins, target_bins))


@contextlib.contextmanager
def single_intra_op_thread():
    """Run torch ops on one thread, then restore the thread count.

    CMIM issues thousands of small, cache-resident ops; with 2 OpenMP threads they were only
    ~1.5x faster when the machine was idle and ~2.5x slower with one core busy elsewhere
    (every parallel region waits for a descheduled thread), so one thread is the robust choice.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class ConditionalInformationTable:
    """I(X_c; Y | X_s) for pairs of columns (c, s), by one bincount per chunk of pairs.

    The counting indices go into two reused int32 workspaces of ``pairs_per_chunk`` rows:
    allocating fresh multi-megabyte index tensors per call cost ~6x more (page faults) than
    the counting itself, and int32 makes ``torch.bincount`` faster than int64.

    Args:
        codes: [m, N] discretised features in [0, bins).
        target: [N] discretised target in [0, target_bins).
    """

    def __init__(
        self, codes: Tensor, target: Tensor, bins: int, target_bins: int, pairs_per_chunk: int
    ):
        self.codes = codes.to(torch.int32)
        # (x, y) coded as x * target_bins + y, pre-multiplied by bins to leave room for z.
        self.scaled_joint = (self.codes * target_bins + target.to(torch.int32)) * bins
        self.cell_shape = (bins, target_bins, bins)
        cells = bins * target_bins * bins
        n_samples = codes.shape[1]
        self.chunk = pairs_per_chunk
        self.index = torch.empty(pairs_per_chunk, n_samples, dtype=torch.int32)
        self.given = torch.empty(pairs_per_chunk, n_samples, dtype=torch.int32)
        self.offsets = torch.arange(pairs_per_chunk, dtype=torch.int32)[:, None] * cells

    def __call__(self, columns: Tensor, given: Tensor) -> Tensor:
        pieces = [
            self._chunk(columns[i : i + self.chunk], given[i : i + self.chunk])
            for i in range(0, columns.shape[0], self.chunk)
        ]
        return torch.cat(pieces)

    def _chunk(self, columns: Tensor, given: Tensor) -> Tensor:
        n_pairs = columns.shape[0]
        index, given_codes = self.index[:n_pairs], self.given[:n_pairs]
        torch.index_select(self.scaled_joint, 0, columns, out=index)
        torch.index_select(self.codes, 0, given, out=given_codes)
        index += given_codes
        index += self.offsets[:n_pairs]
        cells = math.prod(self.cell_shape)
        counts = torch.bincount(index.view(-1), minlength=n_pairs * cells)
        return conditional_mutual_information_from_counts(counts.view(n_pairs, *self.cell_shape))


def cmim_select(
    codes: Tensor,
    target: Tensor,
    k: int,
    bins: int,
    target_bins: int,
    candidates_per_round: int = 16,
    pairs_per_chunk: int = 32,
) -> tuple[Tensor, Tensor]:
    """Greedy CMIM (Fleuret 2004): pick argmax_j min(I(X_j; Y), min_{s selected} I(X_j; Y|X_s)).

    Lazy evaluation as in Fleuret's fast CMIM: each column keeps a partial score (an upper
    bound, since a min only falls) and how many selected columns it has been scored against.
    Each step brings only the columns with the highest bounds up to date, a few at a time,
    until no remaining bound beats the best exact score. Exact ties at zero (columns that add
    nothing, constant ones included) are broken by the marginal information, then by index.

    Args:
        codes: [m, N] discretised features in [0, bins).
        target: [N] discretised target in [0, target_bins).

    Returns:
        (selected column indices [k] in selection order, marginal information [m]).
    """
    n_columns = codes.shape[0]
    marginal = marginal_information(codes, target, bins, target_bins)
    table = ConditionalInformationTable(codes, target, bins, target_bins, pairs_per_chunk)
    scores = marginal.clone()
    scored_against = torch.zeros(n_columns, dtype=torch.int64)
    available = torch.ones(n_columns, dtype=torch.bool)
    selected: list[int] = []
    for _ in range(k):
        best = _lazy_cmim_step(
            scores, scored_against, available, selected, table, candidates_per_round
        )
        if float(scores[best]) <= 0.0:  # all remaining add nothing: prefer informative ones
            best = _most_informative_remaining(marginal, available)
        selected.append(best)
        available[best] = False
    return torch.tensor(selected, dtype=torch.int64), marginal


def _lazy_cmim_step(scores, scored_against, available, selected, pair_information, per_round):
    """Bring the top-bound columns up to date until the best exact score beats every bound."""
    selected_tensor = torch.tensor(selected, dtype=torch.int64)
    order = torch.argsort(torch.where(available, scores, -1.0), descending=True, stable=True)
    order = order[: int(available.sum())]
    best, best_score, position = int(order[0]), -math.inf, 0
    while position < order.shape[0] and float(scores[order[position]]) > best_score:
        batch = order[position : position + per_round]
        batch = batch[scores[batch] > best_score]
        position += per_round
        _update_scores(scores, scored_against, batch, selected_tensor, pair_information)
        top = int(batch[torch.argmax(scores[batch])])
        if float(scores[top]) > best_score:
            best, best_score = top, float(scores[top])
    return best


def _update_scores(scores, scored_against, columns, selected, pair_information):
    """scores[c] = min(scores[c], I(X_c; Y | X_s)) for the selected s that c has not seen."""
    missing = [(int(c), s) for c in columns for s in selected[int(scored_against[c]) :].tolist()]
    if missing:
        pair_columns = torch.tensor([c for c, _ in missing], dtype=torch.int64)
        pair_given = torch.tensor([s for _, s in missing], dtype=torch.int64)
        information = pair_information(pair_columns, pair_given)
        lowest = torch.full_like(scores, math.inf).scatter_reduce(
            0, pair_columns, information, reduce="amin"
        )
        scores[columns] = torch.minimum(scores[columns], lowest[columns])
    scored_against[columns] = len(selected)


def _most_informative_remaining(marginal: Tensor, available: Tensor) -> int:
    return int(torch.argmax(torch.where(available, marginal, -1.0)))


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
    kept for later fits. Buffers: ``selected`` [k], ``mean`` [k], ``marginal_information`` [m]
    (I(X_j; Y) in nats per feature), ``fitted``. Every ``fit`` reselects. The greedy search
    runs on the CPU, on one thread (see :func:`single_intra_op_thread`): N=25000, m=441,
    k=256 took ~1.5-2 s on 2 cores.

    >>> import torch
    >>> from rwdr.reducers import CMISelector
    >>> _ = torch.manual_seed(0)
    >>> phi = torch.randn(1000, 6)
    >>> returns = 3 * phi[:, 4] + 0.1 * torch.randn(1000)
    >>> CMISelector(k=1).fit(phi, returns=returns).selected.tolist()
    [4]
    """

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
    ):
        super().__init__()
        n_features = _check_positive_int("n_features", n_features)
        self.k = _check_positive_int("k", k)
        if self.k is not None and n_features is not None and self.k > n_features:
            raise ValueError(f"k must be at most n_features={n_features}; got {k}")
        self.bins = _check_positive_int("bins", bins, allow_none=False)
        self.target_bins = _check_positive_int("target_bins", target_bins) or self.bins
        self.center = bool(center)
        self.explained_variance_threshold = _check_fraction(
            "explained_variance", explained_variance
        )
        self.candidates_per_round = _check_positive_int(
            "candidates_per_round", candidates_per_round, allow_none=False
        )
        self.eigenvalue_tolerance = float(eigenvalue_tolerance)
        size = n_features or 0
        self.register_buffer("selected", torch.arange(size))
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("marginal_information", torch.zeros(size))
        self.register_buffer("fitted", torch.tensor(False))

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
            return self.selected.shape[0]
        eigenvalues, _ = sorted_eigh(sample_covariance(features))
        return count_components(
            eigenvalues, self.explained_variance_threshold, self.eigenvalue_tolerance
        )

    def _target(self, weights, returns, n_samples, device) -> Tensor:
        if returns is not None:
            return _check_sample_vector("returns", returns, n_samples, device)
        if weights is not None:
            return _check_weights(weights, n_samples, device)
        raise ValueError("CMISelector.fit needs returns or weights to select features against")

    @torch.no_grad()
    def fit(self, features: Tensor, weights: Tensor | None = None, returns: Tensor | None = None):
        features = _check_features(features, self.n_features)
        target = self._target(weights, returns, features.shape[0], features.device)
        k = self._number_to_select(features)
        codes = uniform_bin_codes(features, self.bins).T.contiguous().cpu()
        target_codes = quantile_bin_codes(target, self.target_bins).cpu()
        with single_intra_op_thread():
            selected, marginal = cmim_select(
                codes, target_codes, k, self.bins, self.target_bins, self.candidates_per_round
            )
        self._store("selected", selected)
        self._store("mean", features[:, selected.to(features.device)].mean(dim=0))
        self._store("marginal_information", marginal)
        self._store("fitted", torch.tensor(True))
        return self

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
