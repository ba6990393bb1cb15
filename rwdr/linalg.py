"""Dense linear algebra shared by the reducers and the REPS solver."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

_NUMPY_DTYPES = (torch.float32, torch.float64)


def _numpy_ok(tensor: Tensor) -> bool:
    """Whether ``tensor.numpy()`` shares its memory and numpy's kernels can take it."""
    return (
        tensor.device.type == "cpu" and not tensor.requires_grad and tensor.dtype in _NUMPY_DTYPES
    )


def gram_matrix(rows: Tensor) -> Tensor:
    """``rows^T rows`` for rows [N, m].

    On the CPU through numpy (memory shared, no copy): its BLAS call for ``A^T A`` is a
    symmetric rank-k update that computes one triangle, where torch computes the full product.
    Measured at 25,000 x 441 float64 on one thread: 0.11 s against 0.21 s (docs/benchmarks.md,
    item 4). The BLAS thread count is numpy's (``rwdr.train`` sets it to ``threads``). Tensors
    that need autograd, and other devices, take torch's product.
    """
    if _numpy_ok(rows):
        array = rows.numpy()
        with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf propagate to the checks
            return torch.from_numpy(array.T @ array)
    return rows.T @ rows


def as_float64(tensor: Tensor) -> Tensor:
    """``tensor`` in float64 (itself when it already is).

    On the CPU through numpy's cast, 5-7x faster than torch's ``.to`` for a float32
    25,000 x 441 batch (docs/benchmarks.md): numpy asks the kernel for huge pages for large
    arrays, where torch's fresh 88 MB allocation page-faults 4 KB at a time.
    """
    if tensor.dtype == torch.float64:
        return tensor
    if _numpy_ok(tensor):
        return torch.from_numpy(tensor.numpy().astype(np.float64))
    return tensor.to(torch.float64)


def scaled_rows(rows: Tensor, scale: Tensor) -> Tensor:
    """``scale[:, None] * rows`` in float64 (rows [N, m], scale [N]); through numpy on the CPU,
    where torch's mixed float32 x float64 product is 5x slower (see :func:`as_float64`)."""
    if _numpy_ok(rows) and _numpy_ok(scale):
        array = np.multiply(rows.numpy(), scale.to(torch.float64).numpy()[:, None])
        return torch.from_numpy(array)
    return rows.to(torch.float64) * scale.to(torch.float64)[:, None]


def column_means(rows: Tensor) -> Tensor:
    """Column means of rows [N, m], accumulated and returned in float64."""
    if _numpy_ok(rows):
        return torch.from_numpy(rows.numpy().mean(axis=0, dtype=np.float64))
    return rows.to(torch.float64).mean(dim=0)


def symmetric_eigh(matrix: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.linalg.eigh`` (ascending eigenvalues, eigenvectors as columns); on the CPU
    through numpy's LAPACK (441 x 441 float64, one thread: 19 ms against torch's 23-27 ms)."""
    if _numpy_ok(matrix):
        values, vectors = np.linalg.eigh(matrix.numpy())
        return torch.from_numpy(values), torch.from_numpy(vectors)
    return torch.linalg.eigh(matrix)


def with_constant_column(features: Tensor) -> Tensor:
    """``[1, features]`` for features [N, p] -> [N, p + 1] (the bias of a linear map, in the
    features' dtype and device)."""
    return torch.cat([features.new_ones(features.shape[0], 1), features], dim=1)  # p = 0 too


def fix_signs(vectors: Tensor) -> Tensor:
    """Flip each column so that its largest-magnitude entry is positive (deterministic)."""
    largest = vectors.abs().argmax(dim=0)
    signs = torch.sign(vectors[largest, torch.arange(vectors.shape[1], device=vectors.device)])
    return vectors * torch.where(signs == 0, torch.ones_like(signs), signs)
