"""Conditional information from sparse codes: one reference code per column, plus the entries
off it (pixels sit at their background code in almost every sample).

Gives the same values as :class:`rwdr.reducers.information.ConditionalInformationTable`, bit for
bit, from far fewer counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from rwdr.reducers.base import _require_finite

# Above this fraction of entries off their column's reference code, the sparse counts cost more
# than counting every sample of each pair, and the selection counts densely instead.
SPARSE_FRACTION_LIMIT = 0.25
# Rows sampled to guess each column's most frequent value (only speed depends on the guess).
REFERENCE_SAMPLE_ROWS = 512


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
