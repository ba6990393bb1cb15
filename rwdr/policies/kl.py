"""Closed-form KL between Gaussians and between two linear-Gaussian controllers (docs/method.md,
Algorithm 1 step 7)."""

from __future__ import annotations

import torch

from rwdr.policies.head import LinearGaussianHead


def gaussian_kl(
    loc_p: torch.Tensor, scale_p: torch.Tensor, loc_q: torch.Tensor, scale_q: torch.Tensor
) -> torch.Tensor:
    """Mean over the batch of KL(N_p || N_q), closed form.

    Args:
        loc_p, loc_q: means [..., a] (broadcastable).
        scale_p, scale_q: either standard deviations [..., a] (diagonal covariance) or
            lower-triangular Cholesky factors [..., a, a] (full covariance); one of each is fine.

    Example:
        >>> loc, std = torch.zeros(4, 2), torch.ones(4, 2)
        >>> float(gaussian_kl(loc, std, loc, std))
        0.0
        >>> round(float(gaussian_kl(loc + 1, std, loc, std)), 6)  # 0.5 * |1|^2 * 2 dims
        1.0
    """
    p_diag, q_diag = _is_std(loc_p, scale_p), _is_std(loc_q, scale_q)
    if p_diag and q_diag:
        ratio = scale_p / scale_q
        mahalanobis = ((loc_q - loc_p) / scale_q).pow(2)
        kl = 0.5 * (ratio.pow(2) + mahalanobis - 1.0 - 2.0 * ratio.log()).sum(-1)
        return kl.mean()
    tril_p = torch.diag_embed(scale_p) if p_diag else scale_p
    tril_q = torch.diag_embed(scale_q) if q_diag else scale_q
    batch = torch.broadcast_shapes(tril_p.shape, tril_q.shape)
    tril_p, tril_q = tril_p.expand(batch), tril_q.expand(batch)
    diff = (loc_q - loc_p).expand(batch[:-1]).unsqueeze(-1)
    whitened_scale = torch.linalg.solve_triangular(tril_q, tril_p, upper=False)
    whitened_diff = torch.linalg.solve_triangular(tril_q, diff, upper=False)
    log_det_ratio = 2.0 * (
        tril_q.diagonal(dim1=-2, dim2=-1).log() - tril_p.diagonal(dim1=-2, dim2=-1).log()
    ).sum(-1)
    n_actions = batch[-1]
    kl = 0.5 * (
        whitened_scale.pow(2).sum((-2, -1))
        + whitened_diff.pow(2).sum((-2, -1))
        - n_actions
        + log_det_ratio
    )
    return kl.mean()


def _is_std(loc: torch.Tensor, scale: torch.Tensor) -> bool:
    """A scale with as many dims as its loc is a std vector; one more is a Cholesky factor."""
    if scale.ndim == loc.ndim:
        return True
    if scale.ndim == loc.ndim + 1:
        return False
    raise ValueError(f"scale {tuple(scale.shape)} does not match loc {tuple(loc.shape)}")


@torch.no_grad()
def controller_kl(
    new_head: LinearGaussianHead,
    new_features: torch.Tensor,
    old_head: LinearGaussianHead,
    old_features: torch.Tensor,
) -> torch.Tensor:
    """Mean over states of KL(pi_new(.|x) || pi_old(.|x)) in float64 (docs/method.md,
    Algorithm 1 step 7).

    The two controllers may read different features of the same states (one row per state in
    both), of different dimensions: ``new_features`` = phi~_new(x) [N, n_new] and
    ``old_features`` = phi~_old(x) [N, n_old].

    Example:
        >>> old = LinearGaussianHead(2, 1)
        >>> new = LinearGaussianHead(5, 1)
        >>> float(controller_kl(new, torch.randn(10, 5), old, torch.randn(10, 2)))
        0.0
    """
    if new_features.shape[:-1] != old_features.shape[:-1]:
        raise ValueError("new_features and old_features must describe the same states")
    loc_new, scale_new = (t.double() for t in new_head(new_features))
    loc_old, scale_old = (t.double() for t in old_head(old_features))
    return gaussian_kl(loc_new, scale_new, loc_old, scale_old)
