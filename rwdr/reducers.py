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
"""

from __future__ import annotations

import contextlib
import inspect
import math

import torch
from torch import Tensor, nn

from rwdr.linalg import as_float64, column_means, gram_matrix, scaled_rows, symmetric_eigh

WEIGHTINGS = ("rows", "cov")
# relative diagonal loading of the components' Gram matrix in controller_dims: components with
# no variance in the batch are zero columns, and the loading keeps the factor defined
CONTROLLER_GRAM_JITTER = 1e-12
# Standardized: a feature whose spread is below this fraction of the largest keeps scale 1
STANDARDIZE_MIN_STD = 1e-9
DIMS_RULES = ("threshold", "monotone", "controller")


# --------------------------------------------------------------------------------------------
# Argument checks: clear errors that name the argument and what is allowed.
# --------------------------------------------------------------------------------------------


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")
    return value


def _check_fraction(name: str, value: float) -> float:
    if not (isinstance(value, int | float) and 0.0 < value <= 1.0):
        raise ValueError(f"{name} must be a fraction in (0, 1]; got {value!r}")
    return float(value)


def _check_positive_int(name: str, value: int | None, allow_none: bool = True) -> int | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        allowed = "a positive integer or None" if allow_none else "a positive integer"
        raise ValueError(f"{name} must be {allowed}; got {value!r}")
    return value


def _check_features(
    features: Tensor, n_features: int | None, check_finite: bool = True, float64: bool = True
) -> Tensor:
    """An [N, m] batch (N >= 1) whose m matches the reducer's, as float64.

    ``check_finite=False`` leaves the NaN/inf check to the caller (the eigen reducers check
    their covariance instead, which is far smaller and inherits any NaN or inf).
    ``float64=False`` keeps floating inputs in their dtype (integers still become float64), for
    callers whose first step makes a new float64 array anyway (rwPCA's D Phi)."""
    if not isinstance(features, Tensor) or features.dim() != 2:
        shape = tuple(features.shape) if isinstance(features, Tensor) else type(features)
        raise ValueError(f"features must be a 2-D tensor [N, m]; got {shape}")
    if features.shape[0] < 1:
        raise ValueError("features must hold at least one sample (N >= 1)")
    if n_features is not None and features.shape[1] != n_features:
        raise ValueError(
            f"features must have n_features={n_features} columns; got {tuple(features.shape)}"
        )
    features = features.detach()
    if float64 or not features.is_floating_point():
        features = as_float64(features)
    if check_finite:
        _require_finite(features)
    return features


def _require_finite(*tensors: Tensor) -> None:
    if not all(bool(torch.isfinite(t).all()) for t in tensors):
        raise ValueError("features must be finite (found NaN or inf)")


def _check_sample_vector(name: str, values: Tensor, n_samples: int, device) -> Tensor:
    """A finite [N] vector (weights or returns), as float64 on the features' device."""
    if not isinstance(values, Tensor) or values.shape != (n_samples,):
        shape = tuple(values.shape) if isinstance(values, Tensor) else type(values)
        raise ValueError(f"{name} must be a tensor of shape [N]=({n_samples},); got {shape}")
    values = values.detach().to(device=device, dtype=torch.float64)
    if not torch.isfinite(values).all():
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return values


def _check_weights(weights: Tensor | None, n_samples: int, device) -> Tensor | None:
    """Non-negative weights with a positive sum, rescaled to mean 1 (scale-invariance)."""
    if weights is None:
        return None
    weights = _check_sample_vector("weights", weights, n_samples, device)
    if (weights < 0).any():
        raise ValueError("weights must be non-negative")
    total = weights.sum()
    if total <= 0:
        raise ValueError("weights must have a positive sum")
    # Mean 1: uniform weights become exactly 1.0, so they reproduce unweighted PCA bit for bit.
    return weights / (total / n_samples)


# --------------------------------------------------------------------------------------------
# Covariances (float64). Sample covariance divides by N - 1 like scikit-learn.
# --------------------------------------------------------------------------------------------


def sample_covariance(rows: Tensor, overwrite: bool = False) -> Tensor:
    """Unbiased covariance of the rows of ``rows`` [N, m]; zero for a single sample.

    ``overwrite=True`` centres ``rows`` in place (for a temporary: at N = 25,000, m = 441 a
    fresh centred copy costs about as much as a quarter of the product that follows).
    """
    mean = rows.mean(dim=0)
    centred = rows.sub_(mean) if overwrite else rows - mean
    return gram_matrix(centred) / max(rows.shape[0] - 1, 1)


def streamed_covariance(chunks, n_features: int | None = None) -> tuple[Tensor, Tensor, int]:
    """(unbiased covariance, mean, N) of the rows of an iterable of [n_i, m] chunks, in float64.

    For samples too many to hold in float64 at once (pre-PCA: 500,000 x 441 pixels would take
    1.8 GB, and their centred copy as much again). Each chunk is centred on the first chunk's
    mean ``c`` before its product is accumulated, and the exact correction
    ``Cov = (sum (x - c)(x - c)^T - N (mu - c)(mu - c)^T) / (N - 1)`` removes the shift; with
    ``c`` near ``mu`` the subtraction loses nothing that matters (the identity is exact, the
    correction term small).
    """
    shift = total = products = None
    count = 0
    for chunk in chunks:
        rows = _check_features(chunk, n_features, check_finite=False)
        n_features = rows.shape[1]
        if shift is None:
            shift = rows.mean(dim=0)
            total = torch.zeros_like(shift)
            products = torch.zeros(n_features, n_features, dtype=rows.dtype, device=rows.device)
        # centre in place only a private float64 copy, never the caller's tensor
        centred = rows - shift if rows.data_ptr() == chunk.data_ptr() else rows.sub_(shift)
        total += centred.sum(dim=0)
        products += gram_matrix(centred)
        count += rows.shape[0]
    if count == 0:
        raise ValueError("streamed_covariance got no samples")
    offset = total / count
    covariance = (products - count * torch.outer(offset, offset)) / max(count - 1, 1)
    return covariance, shift + offset, count


def row_weighted_covariance(features: Tensor, weights: Tensor | None) -> Tensor:
    """The paper's Cov(D Phi): the covariance of the rows d_i * phi_i, in float64."""
    if weights is None:
        return sample_covariance(as_float64(features))
    return sample_covariance(scaled_rows(features, weights), overwrite=True)


def weighted_mean(features: Tensor, weights: Tensor | None) -> Tensor:
    if weights is None:
        return features.mean(dim=0)
    return weights @ features / weights.sum()


def weighted_covariance(features: Tensor, weights: Tensor | None, mean: Tensor) -> Tensor:
    """sum_i d_i (phi_i - mu)(phi_i - mu)^T / sum_i d_i (the biased weighted covariance)."""
    if weights is None:
        weights = torch.ones(features.shape[0], dtype=features.dtype, device=features.device)
    scaled = (features - mean) * torch.sqrt(weights / weights.sum())[:, None]
    return gram_matrix(scaled)


# --------------------------------------------------------------------------------------------
# Eigen-decomposition and the dimension rule.
# --------------------------------------------------------------------------------------------


def fix_signs(vectors: Tensor) -> Tensor:
    """Flip each column so that its largest-magnitude entry is positive (deterministic)."""
    largest = vectors.abs().argmax(dim=0)
    signs = torch.sign(vectors[largest, torch.arange(vectors.shape[1], device=vectors.device)])
    return vectors * torch.where(signs == 0, torch.ones_like(signs), signs)


def sorted_eigh(covariance: Tensor) -> tuple[Tensor, Tensor]:
    """Eigenvalues (descending, clamped at 0) and sign-fixed eigenvectors of a symmetric matrix."""
    symmetric = (covariance + covariance.T) / 2  # round-off can break exact symmetry
    eigenvalues, eigenvectors = symmetric_eigh(symmetric)
    eigenvalues = eigenvalues.flip(0).clamp(min=0.0)
    return eigenvalues, fix_signs(eigenvectors.flip(1))


def count_components(
    eigenvalues: Tensor, explained_variance: float, eigenvalue_tolerance: float
) -> int:
    """Smallest n whose leading eigenvalues explain ``explained_variance`` of the total.

    With ``explained_variance == 1`` it counts the eigenvalues above ``eigenvalue_tolerance``
    times the largest (round-off never counts as variance). Always at least 1.
    """
    total = eigenvalues.sum()
    if total <= 0:  # constant data or a single sample: no direction explains anything
        return 1
    if explained_variance >= 1.0:
        return max(1, int((eigenvalues > eigenvalue_tolerance * eigenvalues[0]).sum()))
    cumulative = torch.cumsum(eigenvalues, dim=0) / total
    return min(int((cumulative < explained_variance).sum()) + 1, eigenvalues.shape[0])


def explained_variance_ratios(eigenvalues: Tensor) -> Tensor:
    total = eigenvalues.sum()
    return eigenvalues / total if total > 0 else torch.zeros_like(eigenvalues)


def controller_dims(
    rows: Tensor, components: Tensor, controller_means: Tensor, tolerance: float
) -> int:
    """Smallest n whose leading ``components`` [d, d] still carry the controller (the rule
    ``dims_rule="controller"``, docs/method.md "Dimension rules").

    ``controller_means`` [N, a] are the controller's means on the states of ``rows`` [N, d],
    whitened by its Sigma. Regressed on ``[1, rows @ components[:, :n]]`` (what a controller on
    the n reduced features can express), their residual r costs the KL
    ``0.5 mean_i |r_i|^2``; the n returned is the smallest whose KL is within ``tolerance``
    (``d`` if none is). All prefixes come from one Cholesky factor of the components' Gram
    matrix: forward substitution is Gram-Schmidt in the components' order.
    """
    centred = as_float64(rows) - column_means(rows)  # the constant column takes the means
    targets = controller_means.to(torch.float64)
    targets = targets - targets.mean(0)
    basis = components.to(torch.float64)
    gram = basis.T @ gram_matrix(centred) @ basis
    jitter = CONTROLLER_GRAM_JITTER * float(gram.diagonal().max().clamp_min(1e-300))
    factor, _ = torch.linalg.cholesky_ex(gram + jitter * torch.eye(gram.shape[0]).to(gram))
    coordinates = torch.linalg.solve_triangular(
        factor, basis.T @ (centred.T @ targets), upper=False
    )
    explained = coordinates.pow(2).sum(-1).cumsum(0)
    kl = 0.5 * (targets.pow(2).sum() - explained) / rows.shape[0]
    within = (kl <= tolerance).nonzero()
    return int(within[0]) + 1 if within.numel() else basis.shape[1]


# --------------------------------------------------------------------------------------------
# Base classes.
# --------------------------------------------------------------------------------------------


class _Reducer(nn.Module):
    """Common plumbing: input casting, buffer replacement, state-dict loading with new shapes."""

    def _store(self, name: str, value: Tensor) -> None:
        """Replace buffer ``name`` (new shape allowed), keeping its device and, for floating
        buffers, its dtype (so ``.to(torch.float64)`` survives later fits)."""
        current = self._buffers[name]
        dtype = current.dtype if current.is_floating_point() else value.dtype
        self._buffers[name] = value.detach().to(device=current.device, dtype=dtype).clone()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The stored n (or landmark count, or k) may differ from ours: resize before copying,
        # in the stored memory layout (a transposed layout changes matmul rounding, and a
        # resumed run must compute bit for bit what the uninterrupted one did).
        for name, current in self._buffers.items():
            stored = state_dict.get(prefix + name)
            if current is None or not isinstance(stored, Tensor):
                continue
            if stored.shape != current.shape or stored.stride() != current.stride():
                self._buffers[name] = torch.empty_strided(
                    stored.shape, stored.stride(), dtype=current.dtype, device=current.device
                )
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def affine_map(self) -> tuple[Tensor, Tensor] | None:
        """``(A [m, n], b [n])`` with ``self(phi) == phi @ A + b`` up to rounding, or ``None``
        when the reduction is not affine or its input width is not known yet.

        The controller composes it with its own linear map, so that acting costs one [m, a]
        product per step instead of the [m, n] projection (see ``LinearGaussianPolicy``).
        """
        return None

    def _as_floating(self, features: Tensor, reference: Tensor) -> Tensor:
        """Integer inputs (e.g. raw pixels) become the buffers' dtype; floats keep theirs."""
        return features if features.is_floating_point() else features.to(reference.dtype)

    def _check_input_width(self, features: Tensor) -> None:
        if self.n_features is not None and features.shape[-1] != self.n_features:
            raise ValueError(
                f"features must have n_features={self.n_features} in the last dimension; "
                f"got {tuple(features.shape)}"
            )


class Identity(_Reducer):
    """phi~ = phi (the paper's vanilla setting, ``reducer=none``); ``fit`` is a no-op.

    >>> import torch
    >>> from rwdr.reducers import Identity
    >>> reducer = Identity(n_features=4)
    >>> reducer.fit(torch.randn(10, 4)) is reducer, reducer.n_components
    (True, 4)
    """

    def __init__(self, n_features: int | None = None):
        super().__init__()
        self.n_features = _check_positive_int("n_features", n_features)

    @property
    def n_components(self) -> int | None:
        return self.n_features

    def fit(self, features: Tensor, weights: Tensor | None = None, returns: Tensor | None = None):
        if not isinstance(features, Tensor) or features.dim() != 2:
            shape = tuple(features.shape) if isinstance(features, Tensor) else type(features)
            raise ValueError(f"features must be a 2-D tensor [N, m]; got {shape}")
        if self.n_features is None:
            self.n_features = features.shape[1]
        self._check_input_width(features)
        return self

    def forward(self, features: Tensor) -> Tensor:
        self._check_input_width(features)
        return features

    def affine_map(self) -> tuple[Tensor, Tensor] | None:
        if self.n_features is None:
            return None
        return torch.eye(self.n_features), torch.zeros(self.n_features)


class _EigenReducer(_Reducer):
    """Linear projection phi~(x) = T_n^T (z(x) - mu) from an eigenproblem on a batch.

    ``z`` is the identity for the PCA family and the kernel map for :class:`KernelRWPCA`.
    Subclasses say which covariance (``_covariance_and_mean``) and which lift (``_lift``).
    Buffers: ``mean`` [d], ``components`` [d, n], ``explained_variance`` [n] (eigenvalues in
    the covariance's units), ``explained_variance_ratio`` [n], ``fitted`` (bool).
    """

    def __init__(
        self,
        n_features: int | None = None,
        explained_variance: float = 0.99,
        dims_rule: str = "threshold",
        max_components: int | None = None,
        eigenvalue_tolerance: float = 1e-10,
        controller_kl: float = 0.1,
    ):
        super().__init__()
        if not (isinstance(controller_kl, int | float) and controller_kl > 0):
            raise ValueError(f"controller_kl must be a positive number; got {controller_kl!r}")
        self.controller_kl = float(controller_kl)
        self.explained_variance_threshold = _check_fraction(
            "explained_variance", explained_variance
        )
        self.dims_rule = _check_choice("dims_rule", dims_rule, DIMS_RULES)
        self.max_components = _check_positive_int("max_components", max_components)
        self.eigenvalue_tolerance = float(eigenvalue_tolerance)
        n_features = _check_positive_int("n_features", n_features)
        size = n_features or 0
        # Before the first fit: the identity (mean 0, components eye(m)), n == m.
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("components", torch.eye(size))
        self.register_buffer("explained_variance", torch.zeros(0))
        self.register_buffer("explained_variance_ratio", torch.zeros(0))
        self.register_buffer("fitted", torch.tensor(False))

    # -- shape-derived properties (no device synchronisation in forward) --

    @property
    def n_features(self) -> int | None:
        return self.components.shape[0] or None

    @property
    def n_components(self) -> int | None:
        return self.components.shape[1] or None

    # -- the fit, shared by all eigen reducers --

    @torch.no_grad()
    def fit(
        self,
        features: Tensor,
        weights: Tensor | None = None,
        returns: Tensor | None = None,
        controller_means: Tensor | None = None,
    ):
        """Refit on a batch. ``controller_means`` [N, a]: the current controller's means on
        these states, whitened by its Sigma (``rwdr.trust_region.whitened_means``); read by
        ``dims_rule="controller"`` only (without them that rule is the threshold rule)."""
        features = _check_features(
            features, self.n_features, check_finite=False, float64=self._fit_needs_float64
        )
        weights = _check_weights(weights, features.shape[0], features.device)
        rows, weights, lift_state = self._lift_for_fit(features, weights)
        covariance, mean = self._covariance_and_mean(rows, weights)
        if self.dims_rule != "controller":
            controller_means = None
        elif controller_means is not None and (
            controller_means.ndim != 2 or controller_means.shape[0] != rows.shape[0]
        ):
            raise ValueError(
                f"controller_means must be [N, a] with N={rows.shape[0]}; "
                f"got {tuple(controller_means.shape)}"
            )
        return self._fit_moments(covariance, mean, lift_state, rows, controller_means)

    def _fit_moments(
        self,
        covariance: Tensor,
        mean: Tensor,
        lift_state: dict | None = None,
        rows: Tensor | None = None,
        controller_means: Tensor | None = None,
    ):
        """Eigen-decompose ``covariance`` and store the leading components and ``mean``."""
        _require_finite(covariance, mean)
        lift_state = lift_state or {}
        eigenvalues, eigenvectors = sorted_eigh(covariance)
        floor = 1
        if controller_means is not None:
            floor = controller_dims(rows, eigenvectors, controller_means, self.controller_kl)
        n = self._choose_n(eigenvalues, floor)
        for name, value in lift_state.items():
            self._store(name, value)
        self._store("mean", mean)
        self._store("components", eigenvectors[:, :n])
        self._store("explained_variance", eigenvalues[:n])
        self._store("explained_variance_ratio", explained_variance_ratios(eigenvalues)[:n])
        self._store("fitted", torch.tensor(True))
        return self

    def _choose_n(self, eigenvalues: Tensor, floor: int = 1) -> int:
        """The threshold rule; ``monotone`` never goes below the previous fit's n;
        ``controller`` never below ``floor``, the n that still carries the controller."""
        n = count_components(
            eigenvalues, self.explained_variance_threshold, self.eigenvalue_tolerance
        )
        if self.dims_rule == "monotone" and bool(self.fitted):
            n = max(n, self.components.shape[1])
        n = max(n, floor)
        if self.max_components is not None:
            n = min(n, self.max_components)
        return max(1, min(n, eigenvalues.shape[0]))

    # whether fit hands _lift_for_fit float64 features; False: floats keep their dtype
    _fit_needs_float64 = True

    @property
    def _has_nonlinear_lift(self) -> bool:
        """Whether a subclass lifts the features before the projection (kernel rwPCA)."""
        return type(self)._lift is not _EigenReducer._lift

    def _lift_for_fit(self, features: Tensor, weights: Tensor | None):
        """(rows of the eigenproblem, their weights, extra buffers to store with the fit)."""
        return features, weights, {}

    def _lift(self, features: Tensor) -> Tensor:
        return features

    def _covariance_and_mean(self, rows: Tensor, weights: Tensor | None):
        raise NotImplementedError

    def forward(self, features: Tensor) -> Tensor:
        if self.n_features is None:  # never fitted, width unknown: the identity
            return features
        self._check_input_width(features)
        features = self._as_floating(features, self.components)
        lifted = self._lift(features)
        mean = self.mean.to(lifted.dtype)
        return (lifted - mean) @ self.components.to(lifted.dtype)

    def affine_map(self) -> tuple[Tensor, Tensor] | None:
        if self.n_features is None or self._has_nonlinear_lift:
            return None  # unsized, or a non-linear lift (kernel rwPCA)
        return self.components, -(self.mean @ self.components)

    def extra_repr(self) -> str:
        return (
            f"n_features={self.n_features}, n_components={self.n_components}, "
            f"explained_variance={self.explained_variance_threshold}, dims_rule={self.dims_rule}"
        )


# --------------------------------------------------------------------------------------------
# PCA family.
# --------------------------------------------------------------------------------------------


class PCA(_EigenReducer):
    """Uniform-weight PCA of the batch, refit at every call (``reducer=pca``).

    Equals scikit-learn's ``PCA`` (components up to sign, explained variance, and the n it
    picks for ``n_components=explained_variance``). ``weights`` and ``returns`` are checked
    but ignored. mu is the batch mean.

    >>> import torch
    >>> from rwdr.reducers import PCA
    >>> _ = torch.manual_seed(0)
    >>> phi = torch.randn(200, 2) @ torch.randn(2, 6)     # 2 latent dims in 6 features
    >>> PCA(explained_variance=0.99).fit(phi).n_components
    2
    """

    def _covariance_and_mean(self, rows: Tensor, weights: Tensor | None):
        return sample_covariance(rows), rows.mean(dim=0)


class ReturnWeightedPCA(_EigenReducer):
    """Return-weighted PCA (rwPCA, paper Sec. III-B, ``reducer=rwpca``).

    ``weighting="rows"`` (the paper): eigenproblem Cov(D Phi) T = lambda T, D = diag(d), i.e.
    the unbiased covariance of the rows d_i * phi_i. mu is the plain batch mean of Phi, so the
    batch's reduced features are centred and uniform weights give PCA exactly. Note that
    Cov(D Phi) depends on where the origin of phi lies: with peaked weights it approaches
    the second moment of the high-weight rows about the origin.

    ``weighting="cov"``: the weighted covariance sum_i d_i (phi_i - mu_d)(phi_i - mu_d)^T /
    sum_i d_i with mu = mu_d = sum_i d_i phi_i / sum_i d_i, the weighted mean.

    Either is invariant to the scale of d (weights are rescaled to mean 1 first).
    phi~(x) = T_n^T (phi(x) - mu); n by the explained-variance rule (see ``dims_rule``).

    Args:
        n_features: m; ``None`` = taken from the first fit.
        explained_variance: fraction in (0, 1] of the (weighted) variance kept.
        weighting: ``"rows"`` or ``"cov"``.
        dims_rule: ``"threshold"`` (plain rule), ``"monotone"`` (n never falls below the
            previous fit's n) or ``"controller"`` (n never below what carries the controller
            whose whitened means ``fit`` gets as ``controller_means``; see ``controller_dims``).
        controller_kl: the KL (nats) within which ``"controller"`` must carry it.
        max_components: upper bound on n (``None`` = m).
        eigenvalue_tolerance: eigenvalues below this fraction of the largest count as zero
            when ``explained_variance == 1``.

    >>> import torch
    >>> from rwdr.reducers import ReturnWeightedPCA
    >>> _ = torch.manual_seed(0)
    >>> phi = torch.randn(500, 3) @ torch.randn(3, 20)    # 3 latent dims in 20 features
    >>> d = torch.rand(500)                                # sample weights, any scale
    >>> reducer = ReturnWeightedPCA(explained_variance=0.99).fit(phi, d)
    >>> isinstance(reducer, ReturnWeightedPCA), reducer.n_features, reducer.n_components
    (True, 20, 3)
    >>> reducer(phi).shape
    torch.Size([500, 3])
    """

    def __init__(
        self,
        n_features: int | None = None,
        explained_variance: float = 0.99,
        weighting: str = "rows",
        dims_rule: str = "threshold",
        max_components: int | None = None,
        eigenvalue_tolerance: float = 1e-10,
        controller_kl: float = 0.1,
    ):
        super().__init__(
            n_features,
            explained_variance,
            dims_rule,
            max_components,
            eigenvalue_tolerance,
            controller_kl=controller_kl,
        )
        self.weighting = _check_choice("weighting", weighting, WEIGHTINGS)

    @property
    def _fit_needs_float64(self) -> bool:  # D Phi is made in float64 from any float dtype
        return self.weighting != "rows" or self._has_nonlinear_lift

    def _covariance_and_mean(self, rows: Tensor, weights: Tensor | None):
        if self.weighting == "rows":
            return row_weighted_covariance(rows, weights), column_means(rows)
        mean = weighted_mean(rows, weights)
        return weighted_covariance(rows, weights, mean), mean

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, weighting={self.weighting}"


class PrePCA(PCA):
    """PCA fitted once, then frozen (``reducer=pre_pca``: paper, on samples of the initial
    random controller).

    The first ``fit`` (or an explicit :meth:`pretrain`) fits; later ``fit`` calls return
    ``self`` unchanged. The frozen state is the ``fitted`` buffer, so it survives state_dict.

    >>> import torch
    >>> from rwdr.reducers import PrePCA
    >>> reducer = PrePCA(n_features=5).pretrain(torch.randn(100, 5))
    >>> before = reducer.components.clone()
    >>> bool(torch.equal(reducer.fit(torch.randn(100, 5) * 7).components, before))
    True
    """

    def pretrain(self, features: Tensor) -> PrePCA:
        """Fit on ``features`` now (even when already fitted) and freeze."""
        return super().fit(features)

    @torch.no_grad()
    def pretrain_streamed(self, chunks) -> PrePCA:
        """:meth:`pretrain` on the rows of an iterable of [n_i, m] chunks, never holding them
        all (see :func:`streamed_covariance`); equal to :meth:`pretrain` on their concatenation
        up to float rounding."""
        covariance, mean, _ = streamed_covariance(chunks, self.n_features)
        return self._fit_moments(covariance, mean)

    def fit(
        self,
        features: Tensor,
        weights: Tensor | None = None,
        returns: Tensor | None = None,
        controller_means: Tensor | None = None,
    ):
        if bool(self.fitted):
            return self
        return super().fit(features, weights, returns, controller_means)


# --------------------------------------------------------------------------------------------
# Kernel rwPCA.
# --------------------------------------------------------------------------------------------


def squared_distances(x: Tensor, y: Tensor) -> Tensor:
    """|x_i - y_j|^2 for x [N, m], y [M, m]; centred on y's mean to limit cancellation."""
    centre = y.mean(dim=0)
    x, y = x - centre, y - centre
    dist = (x * x).sum(-1)[:, None] + (y * y).sum(-1)[None, :] - 2 * x @ y.T
    return dist.clamp(min=0.0)


def median_bandwidth(
    squared_dist: Tensor, fallback: float, duplicate_tolerance: float = 1e-6
) -> float:
    """Median heuristic: the median of the pairwise distances between distinct points.

    Pairs closer than ``duplicate_tolerance`` times the largest distance count as duplicates
    (repeated states would otherwise drive the median, hence h, to 0); ``fallback`` when all
    points coincide.
    """
    rows, cols = torch.triu_indices(*squared_dist.shape, offset=1, device=squared_dist.device)
    distances = squared_dist[rows, cols].sqrt()
    if distances.numel() == 0 or distances.max() <= 0:
        return fallback
    distances = distances[distances > duplicate_tolerance * distances.max()]
    return float(interpolated_median(distances)) if distances.numel() else fallback


def interpolated_median(values: Tensor) -> Tensor:
    """Median that averages the two middle values of an even count (as numpy does);
    ``torch.median`` returns the lower one, and ``torch.quantile`` caps the input size."""
    ordered = values.flatten().sort().values
    middle = (ordered.numel() - 1) / 2
    return (ordered[math.floor(middle)] + ordered[math.ceil(middle)]) / 2


def rbf_kernel(squared_dist: Tensor, bandwidth: float | Tensor) -> Tensor:
    """k(x, y) = exp(-|x - y|^2 / (2 h^2))."""
    return torch.exp(-squared_dist / (2 * bandwidth**2))


class KernelRWPCA(ReturnWeightedPCA):
    """Return-weighted kernel PCA (paper Sec. III-B, ``reducer=kpca``).

    M landmarks (a random subset of at most ``landmarks`` batch samples, drawn with a
    ``torch.Generator`` seeded by ``seed`` at every fit, so a fit is a deterministic function
    of its batch) define the kernel map z(x) = [k(x, l_1), ..., k(x, l_M)], RBF kernel
    k(x, y) = exp(-|x - y|^2 / (2 h^2)), h by the median heuristic of the landmarks' pairwise
    distances when ``bandwidth`` is None. K [M, M] is the landmarks' kernel matrix; with the
    landmarks' weights, K_d = D K and Cov(K_d) T = lambda T (``weighting="rows"``, the paper;
    ``"cov"`` = weighted covariance of K's rows). phi~(x) = T_n^T (z(x) - mu), mu the mean of
    K's rows (weighted mean for ``"cov"``). New states are projected through z.

    Buffers add ``landmarks`` [M, m] and ``bandwidth`` (scalar).

    >>> import torch
    >>> from rwdr.reducers import KernelRWPCA
    >>> _ = torch.manual_seed(0)
    >>> reducer = KernelRWPCA(explained_variance=0.9, landmarks=50).fit(torch.randn(200, 4))
    >>> reducer(torch.randn(7, 4)).shape == (7, reducer.n_components)
    True
    """

    def __init__(
        self,
        n_features: int | None = None,
        explained_variance: float = 0.99,
        landmarks: int = 1000,
        bandwidth: float | None = None,
        weighting: str = "rows",
        dims_rule: str = "threshold",
        max_components: int | None = None,
        seed: int = 0,
        eigenvalue_tolerance: float = 1e-10,
        fallback_bandwidth: float = 1.0,
        controller_kl: float = 0.1,
    ):
        super().__init__(
            n_features,
            explained_variance,
            weighting,
            dims_rule,
            max_components,
            eigenvalue_tolerance,
            controller_kl=controller_kl,
        )
        if dims_rule == "controller":  # its eigenproblem's rows are landmarks, not the batch
            raise ValueError("dims_rule='controller' is for pca and rwpca, not kpca")
        self.max_landmarks = _check_positive_int("landmarks", landmarks, allow_none=False)
        if bandwidth is not None and not (
            isinstance(bandwidth, int | float) and math.isfinite(bandwidth) and bandwidth > 0
        ):
            raise ValueError(f"bandwidth must be a positive number or None; got {bandwidth!r}")
        self.fixed_bandwidth = None if bandwidth is None else float(bandwidth)
        self.seed = int(seed)
        self.fallback_bandwidth = float(fallback_bandwidth)
        self.register_buffer("landmarks", torch.zeros(0, n_features or 0))
        self.register_buffer("bandwidth", torch.tensor(self.fixed_bandwidth or 0.0))

    @property
    def n_features(self) -> int | None:
        return self.landmarks.shape[1] or None

    @property
    def n_components(self) -> int | None:
        return self.components.shape[1] if self.landmarks.shape[0] else self.n_features

    def _choose_landmarks(self, n_samples: int, device) -> Tensor:
        generator = torch.Generator().manual_seed(self.seed)
        order = torch.randperm(n_samples, generator=generator)
        return order[: min(self.max_landmarks, n_samples)].to(device)

    def _lift_for_fit(self, features: Tensor, weights: Tensor | None):
        _require_finite(features)  # inf would reach the bandwidth before the covariance check
        chosen = self._choose_landmarks(features.shape[0], features.device)
        landmarks = features[chosen]
        distances = squared_distances(landmarks, landmarks)
        if self.fixed_bandwidth is None:
            bandwidth = median_bandwidth(distances, self.fallback_bandwidth)
        else:
            bandwidth = self.fixed_bandwidth
        state = {"landmarks": landmarks, "bandwidth": torch.tensor(bandwidth, dtype=torch.float64)}
        return rbf_kernel(distances, bandwidth), self._landmark_weights(weights, chosen), state

    @staticmethod
    def _landmark_weights(weights: Tensor | None, chosen: Tensor) -> Tensor | None:
        """The landmarks' weights, rescaled to mean 1; uniform (None) when they are all zero
        (peaked weights whose few heavy samples were not drawn), which is plain kernel PCA."""
        if weights is None:
            return None
        chosen_weights = weights[chosen]
        total = chosen_weights.sum()
        return chosen_weights / (total / chosen.shape[0]) if total > 0 else None

    def _lift(self, features: Tensor) -> Tensor:
        if not self.landmarks.shape[0]:  # not fitted: the identity
            return features
        landmarks = self.landmarks.to(features.dtype)
        flat = features.reshape(-1, features.shape[-1])
        kernel = rbf_kernel(squared_distances(flat, landmarks), self.bandwidth.to(features.dtype))
        return kernel.reshape(*features.shape[:-1], landmarks.shape[0])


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
