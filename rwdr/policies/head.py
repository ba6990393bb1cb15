"""The linear-Gaussian head k + K phi~ with covariance Sigma, refitted in closed form by
weighted maximum likelihood (docs/method.md, "Controller"; the overview is
:mod:`rwdr.policies`'s docstring)."""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from rwdr.linalg import with_constant_column

RELATIVE_EIGENVALUE_FLOOR = 1e-12  # full Sigma: eigenvalues >= this x the largest (Cholesky)

COVARIANCE_TYPES = ("diag", "full")


class LinearGaussianHead(nn.Module):
    """Linear-Gaussian controller u ~ N(k + K phi~, Sigma), refitted by weighted maximum likelihood.

    Args:
        n_features: dimension n of the (reduced) features phi~ at construction.
        n_actions: dimension a of the action u.
        covariance: ``"diag"`` (pixelworld) or ``"full"`` (tetherball's upper-level policy).
        init_std: initial standard deviation; Sigma starts as ``init_std**2 * I`` and the mean at 0.
        ridge: relative ridge of the weighted least squares (see :meth:`fit`).
        min_std: floor on the standard deviations (diag) or on the square roots of the
            eigenvalues of Sigma (full), so that Sigma stays positive definite.

    ``forward(features [..., n])`` returns ``(loc [..., a], scale)``, where ``scale`` is the
    standard deviation [..., a] for ``"diag"`` and the ``scale_tril`` [..., a, a] for ``"full"``.
    The returned tensors are fresh copies, never views of the buffers.

    Example:
        >>> head = LinearGaussianHead(n_features=3, n_actions=2)
        >>> loc, std = head(torch.ones(5, 3))
        >>> loc.shape, std.shape
        (torch.Size([5, 2]), torch.Size([5, 2]))
        >>> bool(loc.abs().max() == 0), bool((std == 1).all())
        (True, True)
        >>> info = head.fit(torch.randn(100, 4), torch.randn(100, 2), torch.rand(100))
        >>> info["skipped"], head.n_features
        (False, 4)
    """

    def __init__(
        self,
        n_features: int,
        n_actions: int,
        covariance: str = "diag",
        init_std: float = 1.0,
        ridge: float = 1e-8,
        min_std: float = 1e-6,
    ) -> None:
        super().__init__()
        if covariance not in COVARIANCE_TYPES:
            raise ValueError(f"covariance must be one of {COVARIANCE_TYPES}, got {covariance!r}")
        if init_std <= 0 or min_std <= 0:
            raise ValueError("init_std and min_std must be positive")
        self.covariance = covariance
        self.ridge = float(ridge)
        self.min_std = float(min_std)
        self.register_buffer("k", torch.zeros(n_actions))
        self.register_buffer("K", torch.zeros(n_actions, n_features))
        self.register_buffer("scale_tril", init_std * torch.eye(n_actions))

    # ----------------------------------------------------------------------------- properties
    @property
    def n_features(self) -> int:
        """Current input dimension n (changes with the reducer)."""
        return self.K.shape[1]

    @property
    def n_actions(self) -> int:
        """Action dimension a (fixed)."""
        return self.k.shape[0]

    @property
    def is_diagonal(self) -> bool:
        """Whether Sigma is diagonal."""
        return self.covariance == "diag"

    @property
    def scale_key(self) -> str:
        """Name of the scale output in the policy: ``"scale"`` (diag) or ``"scale_tril"``."""
        return "scale" if self.is_diagonal else "scale_tril"

    @property
    def log_det_covariance(self) -> float:
        """log det Sigma (the entropy up to constants: 0.5 log det Sigma + a/2 log(2 pi e))."""
        return 2.0 * float(self.scale_tril.diagonal().to(torch.float64).log().sum())

    @property
    def covariance_matrix(self) -> torch.Tensor:
        """Sigma = L L^T, [a, a]."""
        return self.scale_tril @ self.scale_tril.T

    def extra_repr(self) -> str:
        return (
            f"n_features={self.n_features}, n_actions={self.n_actions}, "
            f"covariance={self.covariance!r}, ridge={self.ridge}, min_std={self.min_std}"
        )

    # -------------------------------------------------------------------------------- forward
    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and scale of pi(. | phi~) for features [..., n]."""
        if features.shape[-1] != self.n_features:
            raise ValueError(
                f"expected features with {self.n_features} columns, got {tuple(features.shape)}"
            )
        features = features.to(self.K.dtype)
        loc = self.k + features @ self.K.T
        return loc, self.scale_for(loc)

    def scale_for(self, loc: torch.Tensor) -> torch.Tensor:
        """The state-independent scale, one per row of ``loc`` [..., a]: stds (diag) or L."""
        if self.is_diagonal:
            return self.scale_tril.diagonal().expand_as(loc).clone()
        return self.scale_tril.expand(*loc.shape, self.n_actions).clone()

    # ------------------------------------------------------------------------------------ fit
    @torch.no_grad()
    def fit(
        self, features: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor
    ) -> dict[str, float | bool | str]:
        """Weighted maximum likelihood refit on (features [N, n], actions [N, a], weights [N]).

        mips ``GaussianLinearDiag.weightedMLUpdate``, computed in float64:

        * ``w = d / sum(d)``; ``X = [1, phi~]``.
        * ``[k K] = argmin sum_i w_i |u_i - k - K phi~_i|^2 + lam |K|^2`` with the relative ridge
          ``lam = ridge * trace(X^T W X) / (n + 1)``. The bias ``k`` is *not* regularised: shrinking
          it would pull the mean action towards 0 whenever the features are not centred, and the
          ridge is there only to keep ``X^T W X`` invertible for collinear features. If the system
          is still singular the pseudo-inverse is used (as mips does).
        * ``r_i = u_i - k - K phi~_i``, ``Sigma = sum_i w_i r_i r_i^T / Z`` with
          ``Z = ((sum w)^2 - sum w^2) / sum w`` (diag: only the per-dimension variances).
        * Floor: stds (diag) / square roots of the eigenvalues of Sigma (full) at ``min_std``.

        The input dimension n may differ from the current one: the buffers are replaced with the
        new shapes (same device and dtype as before). Actions are not clipped.

        Returns:
            ``{"skipped": True, "reason": ...}`` and leaves the controller unchanged when the
            weights are non-finite, negative, sum to zero, put all their mass on one sample
            (Z = 0), or the solution is non-finite. Otherwise ``{"skipped": False,
            "n_features", "effective_sample_size" (1 / sum w^2), "bias_correction" (Z),
            "std_min", "std_max"}``.

        Raises:
            ValueError: on inconsistent shapes (a programming error, not a data problem).
        """
        self._check_fit_shapes(features, actions, weights)
        weights = weights.to(torch.float64)
        reason = _invalid_weights_reason(weights)
        if reason is not None:
            return {"skipped": True, "reason": reason}
        w = weights / weights.sum()
        bias_correction = float((w.sum() ** 2 - (w**2).sum()) / w.sum())
        if not bias_correction > 0:
            return {"skipped": True, "reason": "all weight on one sample (Z = 0)"}

        inputs = with_constant_column(features.to(torch.float64))
        targets = actions.to(torch.float64)
        coefficients = weighted_ridge_least_squares(inputs, targets, w, self.ridge)
        residuals = targets - inputs @ coefficients
        covariance = (w[:, None] * residuals).T @ residuals / bias_correction
        scale_tril = self._floored_scale_tril(covariance)

        k, K = coefficients[0], coefficients[1:].T
        if not all(torch.isfinite(t).all() for t in (k, K, scale_tril)):
            return {"skipped": True, "reason": "non-finite solution"}
        self._replace_parameters(k, K, scale_tril)
        std = scale_tril.pow(2).sum(-1).sqrt()  # sqrt(diag(L L^T))
        return {
            "skipped": False,
            "n_features": self.n_features,
            "effective_sample_size": float(1.0 / (w**2).sum()),
            "bias_correction": bias_correction,
            "std_min": float(std.min()),
            "std_max": float(std.max()),
        }

    def _check_fit_shapes(
        self, features: torch.Tensor, actions: torch.Tensor, weights: torch.Tensor
    ) -> None:
        if features.ndim != 2 or actions.ndim != 2 or weights.ndim != 1:
            raise ValueError("fit expects features [N, n], actions [N, a] and weights [N]")
        if not features.shape[0] == actions.shape[0] == weights.shape[0]:
            raise ValueError(
                f"sample counts differ: features {tuple(features.shape)}, "
                f"actions {tuple(actions.shape)}, weights {tuple(weights.shape)}"
            )
        if actions.shape[1] != self.n_actions:
            raise ValueError(f"expected {self.n_actions} action columns, got {actions.shape[1]}")

    def _floored_scale_tril(self, covariance: torch.Tensor) -> torch.Tensor:
        """Cholesky factor of Sigma with the std floor applied (diagonal for ``"diag"``)."""
        if self.is_diagonal:
            std = covariance.diagonal().clamp_min(0.0).sqrt().clamp_min(self.min_std)
            return torch.diag(std)
        covariance = 0.5 * (covariance + covariance.T)
        eigenvalues, eigenvectors = torch.linalg.eigh(covariance)
        # the floor is also relative: actions of scale 1e4-1e5 (tetherball's DMP weights) put
        # Sigma's largest eigenvalue near 1e9, and 1e-12 next to it fails the Cholesky
        largest = float(eigenvalues.max().clamp_min(0.0))
        eigenvalues = eigenvalues.clamp_min(
            max(self.min_std**2, RELATIVE_EIGENVALUE_FLOOR * largest)
        )
        floored = (eigenvectors * eigenvalues) @ eigenvectors.T
        scale_tril, info = torch.linalg.cholesky_ex(0.5 * (floored + floored.T))
        if info.item() != 0:
            return torch.full_like(covariance, math.nan)
        return scale_tril

    def set_parameters(self, k: torch.Tensor, K: torch.Tensor, covariance: torch.Tensor) -> None:
        """Replace the mean map and Sigma (a trust-region step); Sigma floored as in ``fit``."""
        scale_tril = self._floored_scale_tril(covariance.to(torch.float64))
        if not torch.isfinite(scale_tril).all():
            raise ValueError("covariance is not positive semi-definite")
        self._replace_parameters(k, K, scale_tril)

    def set_covariance(self, covariance: torch.Tensor) -> None:
        """Replace Sigma (e.g. widen an imitation start for exploration), floored as in ``fit``."""
        scale_tril = self._floored_scale_tril(covariance.to(self.scale_tril))
        if not torch.isfinite(scale_tril).all():
            raise ValueError("covariance is not positive semi-definite")
        self._replace_parameters(self.k, self.K, scale_tril)

    def _replace_parameters(
        self, k: torch.Tensor, K: torch.Tensor, scale_tril: torch.Tensor
    ) -> None:
        """Replace the buffers (new shapes allowed), keeping their device and dtype."""
        like = {"device": self.k.device, "dtype": self.k.dtype}
        self.k = k.to(**like).contiguous()
        self.K = K.to(**like).contiguous()
        self.scale_tril = scale_tril.to(**like).contiguous()

    # ----------------------------------------------------------------------- state and copies
    def snapshot(self) -> LinearGaussianHead:
        """A detached deep copy (e.g. the old controller for :func:`controller_kl`).

        Example:
            >>> head = LinearGaussianHead(2, 1)
            >>> old = head.snapshot()
            >>> _ = head.fit(torch.randn(50, 3), torch.randn(50, 1), torch.ones(50))
            >>> old.n_features, head.n_features
            (2, 3)
        """
        return copy.deepcopy(self)

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        """Resize ``K`` to the stored feature dimension before the usual shape-checked load."""
        stored_K = state_dict.get(prefix + "K")
        if isinstance(stored_K, torch.Tensor) and stored_K.ndim == 2:
            if stored_K.shape[0] == self.n_actions and stored_K.shape[1] != self.n_features:
                self.K = self.K.new_zeros(stored_K.shape)
        for name in ("k", "K", "scale_tril"):  # the stored layout: resumed runs are bit-exact
            stored, current = state_dict.get(prefix + name), getattr(self, name)
            if isinstance(stored, torch.Tensor) and stored.shape == current.shape:
                if stored.stride() != current.stride():
                    setattr(
                        self,
                        name,
                        torch.empty_strided(
                            stored.shape,
                            stored.stride(),
                            dtype=current.dtype,
                            device=current.device,
                        ),
                    )
        stored_tril = state_dict.get(prefix + "scale_tril")
        if self.is_diagonal and isinstance(stored_tril, torch.Tensor) and stored_tril.ndim == 2:
            if (stored_tril - torch.diag(stored_tril.diagonal())).abs().max() > 0:
                error_msgs.append(
                    f"{prefix}scale_tril is not diagonal but this head has covariance='diag'"
                )
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )


def _invalid_weights_reason(weights: torch.Tensor) -> str | None:
    """Why a weight vector cannot be used for the fit, or None if it can."""
    if not torch.isfinite(weights).all():
        return "non-finite weights"
    if (weights < 0).any():
        return "negative weights"
    if not weights.sum() > 0:
        return "weights sum to zero"
    return None


def weighted_ridge_least_squares(
    inputs: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor, ridge: float
) -> torch.Tensor:
    """Solve (X^T W X + lam P) theta = X^T W U, P = identity without the bias entry (0, 0).

    ``lam = ridge * trace(X^T W X) / dim``. Falls back on the pseudo-inverse when singular;
    returns NaN when the inputs are not finite. Returns theta [n + 1, a]: row 0 is the bias k,
    rows 1: are K^T.
    """
    weighted_inputs = weights[:, None] * inputs
    gram = weighted_inputs.T @ inputs
    rhs = weighted_inputs.T @ targets
    dim = gram.shape[0]
    penalty = torch.ones(dim, dtype=gram.dtype, device=gram.device)
    penalty[0] = 0.0
    gram = gram + torch.diag(penalty * ridge * gram.trace() / dim)
    if not (torch.isfinite(gram).all() and torch.isfinite(rhs).all()):
        return torch.full_like(rhs, math.nan)
    solution, info = torch.linalg.solve_ex(gram, rhs)
    if info.item() != 0 or not torch.isfinite(solution).all():
        solution = torch.linalg.pinv(gram, hermitian=True) @ rhs
    return solution
