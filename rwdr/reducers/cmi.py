"""Filter feature selection by conditional mutual information with the return (``reducer=cmi``)."""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np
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

    CMIM issues thousands of small, cache-resident ops: more OpenMP threads gain little on them
    and stall whenever a core is busy elsewhere (every parallel region waits for a descheduled
    thread), so one thread is the robust choice (docs/method.md, "Defaults").
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class ConditionalInformationTable:
    """I(X_c; Y | X_s) for pairs of columns (c, s), by one bincount per chunk of pairs.

    The dense path, for codes that are not sparse (continuous features): every sample of
    every pair is counted.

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


# Above this fraction of entries off their column's reference code, the sparse counts cost more
# than counting every sample of each pair, and the selection counts densely instead.
SPARSE_FRACTION_LIMIT = 0.25
# Rows sampled to guess each column's most frequent value (only speed depends on the guess).
REFERENCE_SAMPLE_ROWS = 512
# the return's discretisation (a constructor argument only; None: as many bins as the features)
TARGET_BINS = Number(low=1, integer=True, none="bins")


@dataclass
class SparseCodes:
    """Discretised features as one reference code per column plus the entries that differ.

    Pixel features sit at their background (or wall) code in almost every sample, so a pair's
    joint table follows from the few samples where both columns are off their reference and
    from per-column marginals. ``rows``, ``columns``, ``codes`` list those entries sorted by
    row, then column. Every entry whose code differs from its column's reference is listed,
    whichever reference was picked.
    """

    n_samples: int
    bins: int
    reference: np.ndarray  # [m] int64 code per column
    rows: np.ndarray  # [nnz] int64
    columns: np.ndarray  # [nnz] int64
    codes: np.ndarray  # [nnz] int64

    @property
    def n_columns(self) -> int:
        return self.reference.shape[0]

    @classmethod
    def from_features(cls, features: Tensor, bins: int, limit: float = SPARSE_FRACTION_LIMIT):
        """The codes of :func:`uniform_bin_codes` for CPU ``features`` [N, m] (float32 or
        float64), computed (in float64, as there) only where a value is off its column's
        reference value; ``None`` when more than ``limit`` of the values are. Raises on NaN
        or inf (they are off their reference, or are it, and reach a column's range)."""
        reference = _frequent_values(features).numpy()
        values = features.numpy()
        off = values != reference
        if np.count_nonzero(off) > limit * off.size:
            return None
        index = _flat_nonzero(off)
        rows, columns = np.divmod(index, values.shape[1])
        off_values = values.reshape(-1)[index]
        # a column's range: its reference value and its values off it
        low, high = reference.copy(), reference.copy()
        with np.errstate(invalid="ignore"):  # a NaN is refused just below
            np.minimum.at(low, columns, off_values)
            np.maximum.at(high, columns, off_values)
        _require_finite(torch.from_numpy(low), torch.from_numpy(high))
        low, high = low.astype(np.float64), high.astype(np.float64)
        span = high - low
        span[span <= 0] = 1.0

        def binned(values: np.ndarray, column: np.ndarray) -> np.ndarray:
            # uniform_bin_codes' float64 operations, in its order (IEEE: the same results)
            scaled = (values.astype(np.float64) - low[column]) / span[column] * bins
            return np.clip(np.floor(scaled), 0, bins - 1).astype(np.int64)

        codes = binned(off_values, columns)
        reference = binned(reference, np.arange(values.shape[1]))
        return cls._keep_off(values.shape[0], bins, reference, rows, columns, codes)

    @classmethod
    def from_codes(cls, codes: Tensor, bins: int, limit: float = SPARSE_FRACTION_LIMIT):
        """From dense codes [m, N] in [0, bins); ``None`` when more than ``limit`` are off."""
        by_sample = codes.detach().cpu().T.to(torch.int64).contiguous()
        reference = _frequent_values(by_sample).numpy()
        off = by_sample.numpy() != reference
        if np.count_nonzero(off) > limit * off.size:
            return None
        index = _flat_nonzero(off)
        rows, columns = np.divmod(index, off.shape[1])
        values = by_sample.numpy().reshape(-1)[index]
        return cls._keep_off(by_sample.shape[0], bins, reference, rows, columns, values)

    @classmethod
    def _keep_off(cls, n_samples, bins, reference, rows, columns, codes):
        keep = codes != reference[columns]  # a value off its reference can share its bin
        return cls(n_samples, bins, reference, rows[keep], columns[keep], codes[keep])

    def dense(self) -> Tensor:
        """[m, N] int64 codes."""
        codes = np.repeat(self.reference[:, None], self.n_samples, axis=1)
        codes[self.columns, self.rows] = self.codes
        return torch.from_numpy(codes)


def _column_range(features: Tensor) -> tuple[Tensor, Tensor]:
    """Column minima and maxima of CPU ``features`` [N, m], which must be finite (a NaN or an
    inf reaches them). numpy's reductions over rows were ~10x faster than torch's here."""
    values = features.numpy()
    low, high = torch.from_numpy(values.min(axis=0)), torch.from_numpy(values.max(axis=0))
    _require_finite(low, high)
    return low, high


def _frequent_values(by_sample: Tensor) -> Tensor:
    """Each column's most frequent value among evenly spaced rows (a guess: any value works)."""
    stride = max(1, by_sample.shape[0] // REFERENCE_SAMPLE_ROWS)
    return torch.mode(by_sample[::stride], dim=0).values


def _flat_nonzero(mask: np.ndarray) -> np.ndarray:
    """np.flatnonzero of a sparse mask, scanning it 8 entries at a time as uint64 words
    (np.flatnonzero took ~4x longer than the rest of building SparseCodes)."""
    flat = mask.reshape(-1)
    whole = flat.size // 8 * 8
    words = np.flatnonzero(flat[:whole].view(np.uint64))
    hit, byte = np.nonzero(flat[:whole].reshape(-1, 8)[words])
    return np.concatenate([words[hit] * 8 + byte, whole + np.flatnonzero(flat[whole:])])


def _ragged_arange(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """concatenate(arange(s, s + n) for s, n in zip(starts, lengths)), without a Python loop."""
    ends = np.cumsum(lengths)
    return np.repeat(starts - (ends - lengths), lengths) + np.arange(ends[-1] if ends.size else 0)


class SparseConditionalInformation:
    """I(X_c; Y | X_s) of every column c for one given column s at a time, from SparseCodes.

    The joint counts n(z, x, y) of s (z) and c (x) follow from the samples where both are off
    their reference codes (listed through the rows where s is off) and from each column's
    counts n(x, y). Each column keeps only the codes it takes (local codes, its reference
    first), so the tables of s against every c fit in one [V_s, X, target_bins] array, X the
    number of (column, local code) pairs (2-3 codes per pixel rather than ``bins``): first
    every column's reference, then every local code 1, and so on.

    The information is then computed with the arithmetic of
    :func:`conditional_mutual_information_from_counts`, cell for cell, and summed by the same
    torch reduction over the same dense [bins, target_bins, bins] layout per pair: the values
    are bit-identical to :class:`ConditionalInformationTable`'s, so the greedy search makes
    the same choices, ties included. A column s is computed for every c on its first request
    (once s is selected, every remaining column needs it sooner or later).
    """

    def __init__(self, codes: SparseCodes, target: np.ndarray, target_bins: int):
        m, n, bins = codes.n_columns, codes.n_samples, codes.bins
        self.n_samples, self.bins, self.target_bins = n, bins, target_bins
        rows, columns = codes.rows, codes.columns
        target = target.astype(np.int64)
        # local codes: 0 = the reference, then the other codes the column takes, ascending
        present = np.zeros((m, bins), dtype=bool)
        present[columns, codes.codes] = True
        present[np.arange(m), codes.reference] = False
        local_of = np.cumsum(present, axis=1)
        self.n_local = n_local = present.sum(axis=1) + 1
        widest = int(n_local.max())
        # row in X of each (column, local code); -1 where the column has no such code
        self.x_row = np.full((m, widest), -1, dtype=np.int64)
        self.x_row[:, 0] = np.arange(m)
        self.blocks = []  # (columns, first row) of each local code 1, 2, ...
        start = m
        for local in range(1, widest):
            having = np.flatnonzero(n_local > local)
            self.x_row[having, local] = start + np.arange(having.size)
            self.blocks.append((having, start))
            start += having.size
        n_x = start
        code = np.empty(n_x, dtype=np.int64)
        code[:m] = codes.reference
        taken_column, taken_code = np.nonzero(present)
        code[self.x_row[taken_column, local_of[taken_column, taken_code]]] = taken_code
        self.code = code  # [X] the code of each (column, local code)
        local = local_of[columns, codes.codes]
        x = self.x_row[columns, local]  # each off entry's row in X
        # n(x, y) [X, Y]: the off entries, then the reference takes the rest
        joint = np.bincount(x * target_bins + target[rows], minlength=n_x * target_bins)
        joint = joint.reshape(n_x, target_bins)
        joint[:m] = np.bincount(target, minlength=target_bins) - self._off_sums(joint[None])[0]
        self.joint = joint
        self.count_x = joint.sum(1)  # [X] samples per (column, code)
        self.slab = n_x * target_bins  # cells per z
        # entries by row (rows are sorted): their offset x * Y in a z-slab
        self.row_start = np.searchsorted(rows, np.arange(n + 1))
        self.entry_offset = x * target_bins
        row_width = int(np.diff(self.row_start).max(initial=0))
        # as a [N, widest row] table when rows are about as wide (pads count past the end)
        self.row_entries = None
        if n * row_width <= 2 * rows.size:
            trash = widest * self.slab
            small = np.int16 if trash < 2**15 else np.int32  # a smaller table, fewer misses
            self.row_entries = np.full((n, row_width), trash, dtype=small)
            within = np.arange(rows.size) - self.row_start[rows]
            self.row_entries[rows, within] = self.entry_offset
        # entries by column: the samples where each column is off, as z * slab + y offsets
        order = np.argsort(columns.astype(np.int16) if m < 2**15 else columns, kind="stable")
        self.column_start = np.searchsorted(columns[order], np.arange(m + 1))
        self.rows_by_column = rows[order]
        self.row_offset = local[order] * self.slab + target[rows[order]]
        # each cell's place in the dense [m, bins, Y, bins] layout, but for its z code
        column_of_x = np.zeros(n_x, dtype=np.int64)
        column_of_x[:m] = np.arange(m)
        for having, first in self.blocks:
            column_of_x[first : first + having.size] = having
        dense_row = (column_of_x * bins + code)[:, None] * target_bins + np.arange(target_bins)
        self.dense_position = dense_row * bins  # [X, Y]
        self.column_of_x = column_of_x
        self.slot = np.full(m, -1)  # column of ``values`` holding each given column's results
        self.values = np.empty((m, 0))
        self.terms = torch.zeros(m, bins, target_bins, bins, dtype=torch.float64)
        self.ratio = torch.ones(-(-widest * self.slab // 64) * 64, dtype=torch.float64)

    def _off_sums(self, counts: np.ndarray) -> np.ndarray:
        """[V, m, ...]: per column, ``counts`` [V, X, ...] summed over its non-reference rows."""
        m = self.x_row.shape[0]
        sums = np.zeros((counts.shape[0], m, *counts.shape[2:]), dtype=counts.dtype)
        for having, first in self.blocks:
            rows = counts[:, first : first + having.size]
            if having.size == m:  # every column has this code: a plain slice
                sums += rows
            else:
                sums[:, having] += rows
        return sums

    def marginal_counts(self) -> Tensor:
        """[m, bins, Y] counts n(x, y) per column, for mutual_information_from_counts."""
        m = self.x_row.shape[0]
        counts = np.zeros((m * self.bins, self.target_bins), dtype=np.int64)
        counts[self.column_of_x * self.bins + self.code] = self.joint
        return torch.from_numpy(counts.reshape(m, self.bins, self.target_bins))

    def __call__(self, columns: np.ndarray, given: np.ndarray) -> np.ndarray:
        """I(X_c; Y | X_s) for the pairs (columns[i], given[i])."""
        for s in np.unique(given[self.slot[given] < 0]):
            filled = int((self.slot >= 0).sum())
            if filled == self.values.shape[1]:
                grown = np.empty((self.values.shape[0], max(16, 2 * filled)))
                grown[:, :filled] = self.values
                self.values = grown
            self.values[:, filled] = self._column(int(s))
            self.slot[s] = filled
        return self.values[columns, self.slot[given]]

    def _counts(self, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """[V_s, X, Y] counts n(x_s = z, (c, x), y) for every column c, [V_s, X] their sums
        over y, and the rows of X of the columns off their reference where s is."""
        span = slice(self.column_start[s], self.column_start[s + 1])
        off_rows = self.rows_by_column[span]
        if self.row_entries is not None:
            keys = np.take(self.row_entries, off_rows, axis=0) + self.row_offset[span][:, None]
            keys = keys.reshape(-1)
        else:
            starts = self.row_start[off_rows]
            lengths = self.row_start[off_rows + 1] - starts
            keys = self.entry_offset[_ragged_arange(starts, lengths)]
            keys += np.repeat(self.row_offset[span], lengths)
        v, y_bins = int(self.n_local[s]), self.target_bins
        counts = np.bincount(keys, minlength=v * self.slab)[: v * self.slab]
        counts = counts.reshape(v, -1, y_bins)
        sums = np.bincount(keys // y_bins, minlength=counts.size // y_bins)[: counts.size // y_bins]
        sums = sums.reshape(v, -1)
        meeting = np.zeros(self.x_row.shape[0], dtype=bool)
        meeting[self.column_of_x[sums[1:].any(0)]] = True
        # both off: counted above. s at its reference (z = 0): the rest of n(x_c, y)
        np.subtract(self.joint, counts[1] if v == 2 else counts[1:].sum(0), out=counts[0])
        np.subtract(self.count_x, sums[1] if v == 2 else sums[1:].sum(0), out=sums[0])
        # c at its reference (x = 0, the first m rows): the rest of n(x_s, y)
        m, rows_s = self.x_row.shape[0], self.x_row[s, :v]
        counts[:, :m] = self.joint[rows_s][:, None] - self._off_sums(counts)
        sums[:, :m] = self.count_x[rows_s][:, None] - self._off_sums(sums)
        return counts, sums, np.flatnonzero(meeting[self.column_of_x])

    def _column(self, s: int) -> np.ndarray:
        """I(X_c; Y | X_s) for every c: conditional_mutual_information_from_counts' arithmetic.

        A column c that is never off its reference where s is has n(z, x_c = 0, y) =
        n(z, y), n(z, x_c = 0) = n(z) for every z off s's reference: there the ratio is
        n(z, y) n(z) / (n(z) n(z, y)) = 1 exactly and the term 0, as in the dense formula, so
        only the reference slab z = 0 is computed for it.
        """
        counts, count_xz, meeting = self._counts(s)
        rows_s = self.x_row[s, : counts.shape[0]]
        count_yz, count_z, code_s = self.joint[rows_s], self.count_x[rows_s], self.code[rows_s]
        flat = self.terms.view(-1).numpy()
        reference = self._add_terms(
            flat, counts[:1], count_z[:1], count_xz[:1], count_yz[:1], code_s[:1], slice(None)
        )
        others = self._add_terms(
            flat,
            counts[1:, meeting],
            count_z[1:],
            count_xz[1:, meeting],
            count_yz[1:],
            code_s[1:],
            meeting,
        )
        sums = self.terms.sum(dim=(-3, -2, -1)).numpy()
        flat[reference] = 0.0
        flat[others] = 0.0
        return np.maximum(sums / float(self.n_samples), 0.0)

    def _add_terms(self, flat, counts, count_z, count_xz, count_yz, code_z, rows) -> np.ndarray:
        """Write n log(n n(z) / (n(x, z) n(y, z))) of the cells [z, x, y] of ``counts`` (rows
        ``rows`` of X) into the dense terms; return where (integer products are exact in int64
        as in float64)."""
        padded = self.ratio[: -(-counts.size // 64) * 64]  # whole vector blocks for torch.log
        ratio = padded.numpy()[: counts.size].reshape(counts.shape)
        denominator = np.einsum("zx,zy->zxy", count_xz, count_yz)
        np.maximum(denominator, 1, out=denominator)
        np.multiply(counts, count_z[:, None, None], out=ratio)
        np.divide(ratio, denominator, out=ratio)
        np.putmask(ratio, counts == 0, 1.0)  # 0 log 0 = 0 log 1
        logs = torch.log(padded).numpy()[: counts.size].reshape(counts.shape)
        position = self.dense_position[rows] + code_z[:, None, None]
        flat[position] = counts * logs
        return position


def cmim_select(
    codes: Tensor | SparseCodes,
    target: Tensor,
    k: int,
    bins: int,
    target_bins: int,
    candidates_per_round: int = 16,
    pairs_per_chunk: int = 32,
    sparse_limit: float = SPARSE_FRACTION_LIMIT,
) -> tuple[Tensor, Tensor]:
    """Greedy CMIM (Fleuret 2004): pick argmax_j min(I(X_j; Y), min_{s selected} I(X_j; Y|X_s)).

    Lazy evaluation as in Fleuret's fast CMIM: each column keeps a partial score (an upper
    bound, since a min only falls) and how many selected columns it has been scored against.
    Each step brings only the columns with the highest bounds up to date, a few at a time,
    until no remaining bound beats the best exact score. Exact ties at zero (columns that add
    nothing, constant ones included) are broken by the marginal information, then by index.

    The information comes from :class:`SparseConditionalInformation` when the codes are
    sparse (at most ``sparse_limit`` of the entries off their column's reference code, as
    pixels are), else from :class:`ConditionalInformationTable`; both give the same values
    bit for bit, so the choice only changes the speed.

    Args:
        codes: [m, N] discretised features in [0, bins), or their :class:`SparseCodes`.
        target: [N] discretised target in [0, target_bins).

    Returns:
        (selected column indices [k] in selection order, marginal information [m]).
    """
    sparse = codes
    if not isinstance(codes, SparseCodes):
        sparse = SparseCodes.from_codes(codes, bins, sparse_limit)
    target_numpy = target.cpu().numpy()
    if sparse is not None:
        information = SparseConditionalInformation(sparse, target_numpy, target_bins)
        marginal = mutual_information_from_counts(information.marginal_counts())
    else:
        table = ConditionalInformationTable(codes, target, bins, target_bins, pairs_per_chunk)
        marginal = marginal_information(codes, target, bins, target_bins)

        def information(columns, given):
            return table(torch.from_numpy(columns), torch.from_numpy(given)).numpy()

    return torch.from_numpy(
        _lazy_cmim(marginal.numpy(), k, information, candidates_per_round)
    ), marginal


def _lazy_cmim(marginal: np.ndarray, k: int, information, per_round: int) -> np.ndarray:
    n_columns = marginal.shape[0]
    scores = marginal.copy()
    scored_against = np.zeros(n_columns, dtype=np.int64)
    available = np.ones(n_columns, dtype=bool)
    selected = np.zeros(k, dtype=np.int64)
    for step in range(k):
        best = _lazy_cmim_step(
            scores, scored_against, available, selected[:step], information, per_round
        )
        if scores[best] <= 0.0:  # all remaining add nothing: prefer informative ones
            best = int(np.argmax(np.where(available, marginal, -1.0)))
        selected[step] = best
        available[best] = False
    return selected


def _lazy_cmim_step(scores, scored_against, available, selected, information, per_round):
    """Bring the top-bound columns up to date until the best exact score beats every bound."""
    # descending, ties in index order (negation is exact)
    order = np.argsort(-np.where(available, scores, -1.0), kind="stable")
    order = order[: int(available.sum())]
    best, best_score, position = int(order[0]), -math.inf, 0
    while position < order.shape[0] and scores[order[position]] > best_score:
        batch = order[position : position + per_round]
        batch = batch[scores[batch] > best_score]
        position += per_round
        _update_scores(scores, scored_against, batch, selected, information)
        top = int(batch[np.argmax(scores[batch])])
        if scores[top] > best_score:
            best, best_score = top, float(scores[top])
    return best


def _update_scores(scores, scored_against, columns, selected, information):
    """scores[c] = min(scores[c], I(X_c; Y | X_s)) for the selected s that c has not seen."""
    missing = selected.shape[0] - scored_against[columns]
    if missing.sum() > 0:
        pair_columns = np.repeat(columns, missing)
        pair_given = selected[_ragged_arange(scored_against[columns], missing)]
        values = information(pair_columns, pair_given)
        has_pairs = missing > 0
        first = np.cumsum(missing)[has_pairs] - missing[has_pairs]
        lowest = np.minimum.reduceat(values, first)
        touched = columns[has_pairs]
        scores[touched] = np.minimum(scores[touched], lowest)
    scored_against[columns] = selected.shape[0]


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

    Held features (issue 26, item 5): a re-selection that drops features the controller reads
    leaves no point of the trust region's path within its bound (the old mean map cannot be
    expressed on the new features). When ``fit`` gets ``controller_means`` (the old controller's
    whitened means on the batch, ``rwdr.trust_region.whitened_means``; the refit passes them when
    its trust region is on), the previously selected features that CMIM dropped (every feature
    before the first fit) stay in the selection, after the ``k`` chosen ones, until the
    controller no longer needs them: a held feature is dropped (cheapest first) only while the
    old means, regressed on the features that remain, leave a KL of at most ``controller_kl``
    (:meth:`_held_features`), which is then the trust region's start, so the refit stays
    feasible. Without ``controller_means`` a fit is the paper's plain re-selection.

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
