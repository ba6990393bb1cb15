"""What every reducer shares: argument checks, covariances, the eigenproblem, the base classes
and the identity (``reducer=none``); the dimension rules they apply are in
``rwdr.reducers.dims_rules``."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from rwdr.linalg import as_float64, fix_signs, gram_matrix, scaled_rows, symmetric_eigh
from rwdr.ranges import FRACTION, POSITIVE, POSITIVE_INTEGER, Number, OneOf, check_value
from rwdr.reducers.dims_rules import (
    CONTROLLER_DIMS_RULES,
    DIMS_RULES,
    basis_around,
    carried_shares,
    controller_dims,
    controller_reads_nothing,
    controller_share_dims,
    controller_union_directions,
    count_components,
    explained_variance_ratios,
    mean_spread,
    responsive_directions,
    split_controller_means,
)

WEIGHTINGS = ("rows", "cov")
# Standardized: a feature whose spread is below this fraction of the largest keeps scale 1
STANDARDIZE_MIN_STD = 1e-9

# What each option allows, declared once: the constructors check their arguments against these
# (rwdr.ranges.check_value) and rwdr.config's ReducerConf fields declare the same objects, so a
# direct call and a reducer.* key are refused with the same words.
EXPLAINED_VARIANCE = FRACTION
DIMS_RULE = OneOf(DIMS_RULES)
MAX_COMPONENTS = Number(low=1, integer=True, none="no cap")
CONTROLLER_KL = POSITIVE
CONTROLLER_SHARE = FRACTION
# 0: the new refit adds no directions (it is read by ``leading_share`` only)
REFIT_SHARE = Number(low=0, high=1, none="controller_share")
# union_refit: the refit's directions while the old controller reads less than this fraction
REFIT_WHILE_BELOW = Number(low=0, low_open=True, none="always")
REFIT_READS_AT_MOST = Number(low=1, none="no bound")
# union, union_refit: the leading n carry at least this share of what the controller reads
LEADING_SHARE = Number(low=0, high=1, low_open=True, none="off")
REFIT_SIGNIFICANCE = Number(low=0, high=1, low_open=True, high_open=True, none="off")
# the responsive directions' test level, and the steps ahead whose response it sums
RESPONSE_SIGNIFICANCE = Number(low=0, high=1, low_open=True, high_open=True, none="off")
RESPONSE_LAGS = POSITIVE_INTEGER
# union_refit's significance test: what counts as one independent sample (docs/method.md)
SIGNIFICANCE_UNITS = ("step", "episode")
SIGNIFICANCE_UNIT = OneOf(SIGNIFICANCE_UNITS)
DIMS_PATIENCE = POSITIVE_INTEGER
WEIGHTING = OneOf(WEIGHTINGS)  # rwpca
LANDMARKS = POSITIVE_INTEGER  # kpca
BANDWIDTH = Number(low=0, low_open=True, none="the median heuristic")  # kpca
FEATURES_KEPT = Number(low=1, integer=True, none="the dimension PCA finds on the first batch")
BINS = Number(low=2, integer=True, why="one bin carries no information")  # cmi
N_FEATURES = Number(low=1, integer=True, none="set by the first fit")


# --------------------------------------------------------------------------------------------
# Data checks: clear errors that name the argument and what is allowed (the options' ranges
# are the declarations above).
# --------------------------------------------------------------------------------------------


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


def sorted_eigh(covariance: Tensor) -> tuple[Tensor, Tensor]:
    """Eigenvalues (descending, clamped at 0) and sign-fixed eigenvectors of a symmetric matrix."""
    symmetric = (covariance + covariance.T) / 2  # round-off can break exact symmetry
    eigenvalues, eigenvectors = symmetric_eigh(symmetric)
    eigenvalues = eigenvalues.flip(0).clamp(min=0.0)
    return eigenvalues, fix_signs(eigenvectors.flip(1))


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
        self.n_features = check_value(N_FEATURES, "n_features", n_features)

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
        controller_share: float = 0.95,
        dims_patience: int = 3,
        full_until_controller: bool = False,
        refit_share: float | None = None,
        refit_significance: float | None = None,
        fall_patience: int = 1,
        refit_significance_unit: str = "step",
        leading_share: float | None = None,
        refit_gate: bool = False,
        refit_while_below: float | None = None,
        refit_reads_at_most: float | None = None,
        response_significance: float | None = None,
        response_lags: int = 5,
    ):
        super().__init__()
        # any rule: directions beyond the kept ones stay where the features along them respond
        # to the exploration noise at this level (docs/method.md, "Dimension rules", session 12)
        self.response_significance = check_value(
            RESPONSE_SIGNIFICANCE, "response_significance", response_significance
        )
        self.response_lags = int(check_value(RESPONSE_LAGS, "response_lags", response_lags))
        # union_refit's gates: a refit whose whitened means vary more than this multiple of an
        # old controller that reads something is noise, not a direction the controller needs,
        # and opens neither gate; the start's (K = 0) refit is exempt, the pendulum needs it
        # (docs/method.md, "Dimension rules", session 11)
        self.refit_reads_at_most = check_value(
            REFIT_READS_AT_MOST, "refit_reads_at_most", refit_reads_at_most
        )
        # union_refit: the refit adds its own directions only while the old controller's
        # whitened mean variance is below this fraction of the refit's (None: always)
        self.refit_while_below = check_value(
            REFIT_WHILE_BELOW, "refit_while_below", refit_while_below
        )
        # union_refit with leading_share: the refit adds its own directions only at a refit
        # where the threshold's leading n carry less than leading_share of what it reads
        self.refit_gate = bool(refit_gate)
        if self.refit_gate and leading_share is None:
            raise ValueError("refit_gate=true needs leading_share (the share its gate compares)")
        if self.refit_reads_at_most is not None and not (
            self.refit_gate or self.refit_while_below is not None
        ):
            raise ValueError(
                "refit_reads_at_most needs refit_gate or refit_while_below (the gates it shuts)"
            )
        # controller rules: keep every direction while the old controller reads no feature
        self.full_until_controller = bool(full_until_controller)
        self.controller_kl = float(check_value(CONTROLLER_KL, "controller_kl", controller_kl))
        self.controller_share = float(
            check_value(CONTROLLER_SHARE, "controller_share", controller_share)
        )
        # union_refit: the new refit's share may differ from the old controller's, whose full
        # share keeps the trust region's start feasible (docs/method.md, "Dimension rules")
        refit_share = check_value(REFIT_SHARE, "refit_share", refit_share)
        self.refit_share = self.controller_share if refit_share is None else float(refit_share)
        # union_refit: only the new refit's significant directions (None: all of them)
        self.refit_significance = check_value(
            REFIT_SIGNIFICANCE, "refit_significance", refit_significance
        )
        # its test's independent unit: each step (HC0) or each episode (cluster-robust)
        self.refit_significance_unit = check_value(
            SIGNIFICANCE_UNIT, "refit_significance_unit", refit_significance_unit
        )
        # union, union_refit: n never below the fewest leading components that carry this
        # share of the controller means given to fit (None: no such floor)
        self.leading_share = check_value(LEADING_SHARE, "leading_share", leading_share)
        self.dims_patience = check_value(DIMS_PATIENCE, "dims_patience", dims_patience)
        # union, union_refit: the same patience before the threshold's n falls (1: at once)
        self.fall_patience = check_value(DIMS_PATIENCE, "fall_patience", fall_patience)
        self.explained_variance_threshold = float(
            check_value(EXPLAINED_VARIANCE, "explained_variance", explained_variance)
        )
        self.dims_rule = check_value(DIMS_RULE, "dims_rule", dims_rule)
        self.max_components = check_value(MAX_COMPONENTS, "max_components", max_components)
        self.eigenvalue_tolerance = float(eigenvalue_tolerance)
        n_features = check_value(N_FEATURES, "n_features", n_features)
        size = n_features or 0
        # Before the first fit: the identity (mean 0, components eye(m)), n == m.
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("components", torch.eye(size))
        self.register_buffer("explained_variance", torch.zeros(0))
        self.register_buffer("explained_variance_ratio", torch.zeros(0))
        self.register_buffer("fitted", torch.tensor(False))
        if self._patience > 1:  # refits in a row that asked for fewer dims
            self.register_buffer("dims_pending", torch.tensor(0))
            if self.dims_rule != "hysteresis":  # union's n without the directions it adds,
                self.register_buffer("dims_leading", torch.tensor(0))
                # and the most the threshold asked for in the current run of refits asking less
                self.register_buffer("dims_asked", torch.tensor(0))

    @property
    def _patience(self) -> int:
        """Refits in a row the threshold must ask for fewer components before n falls."""
        if self.dims_rule == "hysteresis":
            return self.dims_patience
        return self.fall_patience if self.dims_rule in ("union", "union_refit") else 1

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
        exploration_noise: Tensor | None = None,
        episodes: Tensor | None = None,
    ):
        """Refit on a batch. ``controller_means`` [N, a]: the current controller's means on
        these states, whitened by its Sigma (``rwdr.trust_region.whitened_means``); read by
        the rules in ``CONTROLLER_DIMS_RULES`` only (without them those are the threshold
        rule). ``exploration_noise`` [N, a] (each step's whitened exploration noise) and
        ``episodes`` [N] (each step's episode, contiguous): read with
        ``response_significance`` only (:func:`responsive_directions`)."""
        features = _check_features(
            features, self.n_features, check_finite=False, float64=self._fit_needs_float64
        )
        weights = _check_weights(weights, features.shape[0], features.device)
        rows, weights, lift_state = self._lift_for_fit(features, weights)
        covariance, mean = self._covariance_and_mean(rows, weights)
        if self.dims_rule not in CONTROLLER_DIMS_RULES:
            controller_means = None
        elif controller_means is not None and (
            controller_means.ndim != 2 or controller_means.shape[0] != rows.shape[0]
        ):
            raise ValueError(
                f"controller_means must be [N, a] with N={rows.shape[0]}; "
                f"got {tuple(controller_means.shape)}"
            )
        responses = None
        if self.response_significance is not None and exploration_noise is not None:
            count = rows.shape[0]
            shaped = exploration_noise.ndim == 2 and exploration_noise.shape[0] == count
            if not shaped or episodes is None or episodes.numel() != count:
                raise ValueError(
                    f"exploration_noise must be [N, a] and episodes [N] with N={count}"
                )
            responses = (exploration_noise, episodes)
        return self._fit_moments(covariance, mean, lift_state, rows, controller_means, responses)

    def _fit_moments(
        self,
        covariance: Tensor,
        mean: Tensor,
        lift_state: dict | None = None,
        rows: Tensor | None = None,
        controller_means: Tensor | None = None,
        responses: tuple[Tensor, Tensor] | None = None,
    ):
        """Eigen-decompose ``covariance`` and store the leading components and ``mean``."""
        _require_finite(covariance, mean)
        lift_state = lift_state or {}
        eigenvalues, eigenvectors = sorted_eigh(covariance)
        floor = 1
        if (
            controller_means is not None
            and self.full_until_controller
            and controller_reads_nothing(controller_means)
        ):  # nothing to protect yet, and the variance ranks distractors first: no reduction
            floor = eigenvalues.shape[0]
        elif controller_means is not None and self.dims_rule == "controller":
            floor = controller_dims(rows, eigenvectors, controller_means, self.controller_kl)
        elif controller_means is not None and self.dims_rule == "share":
            floor = controller_share_dims(
                rows, eigenvectors, controller_means, self.controller_share
            )
        elif controller_means is not None and self.leading_share is not None:
            # union, union_refit: a variance ranking that puts what the controller (and the
            # new refit) read last must not cut it; the added directions carry the rest
            floor = controller_share_dims(rows, eigenvectors, controller_means, self.leading_share)
        n = self._choose_n(eigenvalues, floor)
        if "dims_leading" in self._buffers:
            self._store("dims_leading", torch.tensor(n))
        components, kept = eigenvectors[:, :n], eigenvalues[:n]
        ratios = explained_variance_ratios(eigenvalues)[:n]
        extra = eigenvectors[:, :0]
        if controller_means is not None and self.dims_rule in ("union", "union_refit"):
            enters = self._refit_enters(rows, eigenvalues, eigenvectors, controller_means)
            extra = self._union_directions(
                rows, eigenvectors, n, controller_means, refit_enters=enters
            )
        if responses is not None:  # and what the actions move, outside all of those
            basis = basis_around(eigenvectors, n, extra)
            room = None
            if self.max_components is not None:
                room = self.max_components - n - extra.shape[1]
            responsive = responsive_directions(
                rows,
                basis[:, n + extra.shape[1] :],
                *responses,
                self.response_lags,
                self.response_significance,
                room,
            ).to(eigenvectors)
            extra = torch.cat([extra, responsive], 1)
        if extra.shape[1]:
            variance = ((covariance.to(extra) @ extra) * extra).sum(0).clamp(min=0.0)
            total = eigenvalues.sum()
            components = torch.cat([components, extra], 1)
            kept = torch.cat([kept, variance])
            extra_ratios = variance / total if total > 0 else torch.zeros_like(variance)
            ratios = torch.cat([ratios, extra_ratios])
        for name, value in lift_state.items():
            self._store(name, value)
        self._store("mean", mean)
        self._store("components", components)
        self._store("explained_variance", kept)
        self._store("explained_variance_ratio", ratios)
        self._store("fitted", torch.tensor(True))
        return self

    def _refit_enters(
        self, rows: Tensor, eigenvalues: Tensor, eigenvectors: Tensor, controller_means: Tensor
    ) -> bool:
        """``union_refit``: whether the new refit (the means' second half) adds directions of
        its own at this fit. ``refit_while_below``: while the old controller's whitened means
        vary less than that fraction of the refit's; ``refit_gate``: where the threshold's n
        leading components carry less than ``leading_share`` of the refit; with both, where
        either holds; with neither, always. ``refit_reads_at_most``: never where the refit's
        whitened means vary more than that multiple of an old controller's that reads
        something."""
        if self.dims_rule != "union_refit" or not (
            self.refit_gate or self.refit_while_below is not None
        ):
            return True
        old, refit = split_controller_means(controller_means)
        old_spread, refit_spread = mean_spread(old), mean_spread(refit)
        at_most, below = self.refit_reads_at_most, self.refit_while_below
        if at_most is not None and 0 < old_spread and at_most * old_spread < refit_spread:
            return False
        if below is not None and old_spread < below * refit_spread:
            return True
        if not self.refit_gate:
            return False
        n_threshold = count_components(
            eigenvalues, self.explained_variance_threshold, self.eigenvalue_tolerance
        )
        carried = carried_shares(rows, eigenvectors, refit)
        return bool(carried[n_threshold - 1] < self.leading_share)

    def _union_directions(
        self,
        rows: Tensor,
        eigenvectors: Tensor,
        n: int,
        controller_means: Tensor,
        refit_enters: bool = True,
    ) -> Tensor:
        """[d, e]: the directions ``union`` adds to the n leading ``eigenvectors``. With
        ``union_refit`` and a ``refit_share`` apart from ``controller_share``, the means are
        [old | refit] (a columns each): first what carries ``controller_share`` of the old
        controller, then, outside those and where ``refit_enters``, what carries
        ``refit_share`` of the new refit."""
        room = None if self.max_components is None else self.max_components - n
        shared = self.dims_rule != "union_refit" or self.refit_share == self.controller_share
        if shared:
            return controller_union_directions(
                rows, eigenvectors, n, controller_means, self.controller_share, room
            ).to(eigenvectors)
        old, refit = split_controller_means(controller_means)
        first = controller_union_directions(
            rows, eigenvectors, n, old, self.controller_share, room
        ).to(eigenvectors)
        if not refit_enters:
            return first
        basis = basis_around(eigenvectors, n, first)
        room = None if room is None else room - first.shape[1]
        second = controller_union_directions(
            rows, basis, n + first.shape[1], refit, self.refit_share, room
        ).to(eigenvectors)
        return torch.cat([first, second], 1)

    def _choose_n(self, eigenvalues: Tensor, floor: int = 1) -> int:
        """The threshold rule; ``monotone`` never goes below the previous fit's n;
        ``controller`` and ``share`` never below ``floor``, the n that still carries the
        controller; ``hysteresis`` lowers n only once the threshold has asked for fewer dims
        ``dims_patience`` refits in a row, to the last n asked; ``union`` and ``union_refit``
        with ``fall_patience`` > 1 likewise, to the most asked in that run of refits (one
        peaked batch's low n is not taken); ``gradual`` lowers n by at most one per refit."""
        n = count_components(
            eigenvalues, self.explained_variance_threshold, self.eigenvalue_tolerance
        )
        previous = self.components.shape[1] if bool(self.fitted) else None
        if self.dims_rule == "monotone" and previous is not None:
            n = max(n, previous)
        elif self.dims_rule == "gradual" and previous is not None:
            n = max(n, previous - 1)
        elif self._patience > 1 and previous is not None:
            if "dims_leading" in self._buffers:
                previous = int(self.dims_leading)
            if n < previous:
                pending = int(self.dims_pending) + 1
                if "dims_asked" in self._buffers:  # fall to the least reduction asked for
                    asked = n if pending == 1 else max(n, int(self.dims_asked))
                    self._store("dims_asked", torch.tensor(asked))
                    n = asked
                if pending < self._patience:
                    n = previous
                else:
                    pending = 0
            else:
                pending = 0
            self._store("dims_pending", torch.tensor(pending))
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
