"""Plug-in information estimators on discretised features, and the dense pair table.

The counting behind the CMI reducer (``rwdr.reducers.cmi``): features and the target are
binned to integer codes, and mutual and conditional mutual information come from joint counts.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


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
