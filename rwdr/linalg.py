"""Dense linear algebra shared by the reducers and the REPS solver."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

_NUMPY_GRAM_DTYPES = (torch.float32, torch.float64)


def gram_matrix(rows: Tensor) -> Tensor:
    """``rows^T rows`` for rows [N, m].

    On the CPU through numpy (memory shared, no copy): its BLAS call for ``A^T A`` is a
    symmetric rank-k update that computes one triangle, where torch computes the full product.
    Measured at 25,000 x 441 float64 on one thread: 0.11 s against 0.21 s (docs/benchmarks.md,
    item 4). The BLAS thread count is numpy's (``rwdr.train`` sets it to ``threads``). Tensors
    that need autograd, and other devices, take torch's product.
    """
    if rows.device.type == "cpu" and not rows.requires_grad and rows.dtype in _NUMPY_GRAM_DTYPES:
        array = rows.numpy()
        with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf propagate to the checks
            return torch.from_numpy(array.T @ array)
    return rows.T @ rows
