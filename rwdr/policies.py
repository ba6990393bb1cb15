"""Linear-Gaussian controller pi(u | phi~(x)) = N(k + K phi~(x), Sigma) and its TensorDict policy.

docs/method.md, "Controller" (paper Sec. III; mips ``GaussianLinearDiag``/``GaussianLinearFull``):

* :class:`LinearGaussianHead` holds ``k`` [a], ``K`` [a, n] and ``scale_tril`` [a, a] (the Cholesky
  factor of Sigma; kept diagonal for ``covariance="diag"``) as *buffers*: REPS refits them in
  closed form (:meth:`LinearGaussianHead.fit`), no gradient optimiser ever touches them.
  The number of features ``n`` follows the reducer: ``fit`` replaces the buffers with new shapes
  and ``load_state_dict`` resizes them to the stored ``n``.
* :func:`gaussian_kl` and :func:`controller_kl` give the closed-form KL used by the stopping rule
  (docs/method.md, Algorithm 1 step 7), also between controllers that read features of
  different dimension.
* :func:`make_policy` chains reducer -> head -> sampler into one
  :class:`LinearGaussianPolicy` (a :class:`~tensordict.nn.TensorDictModuleBase`) that samples
  under ``ExplorationType.RANDOM`` (its default) and returns ``loc`` under ``DETERMINISTIC``.

Actions are never clipped here, neither by the fit nor by the policy: the environment clips them
to its action space (docs/method.md, "Controller").
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torch import nn
from torchrl.modules import IndependentNormal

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


# ------------------------------------------------------------------------------------------- KL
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


# --------------------------------------------------------------------------------------- policy
def _owned_tensors(module: nn.Module, out: list) -> None:
    """Every buffer and parameter of ``module`` and its submodules (None entries too), appended
    to ``out``: what ``buffers()`` and ``parameters()`` hold, read from the modules' dicts,
    which costs a tenth of their named walk (read at every step of a Collector)."""
    out.extend(module._buffers.values())
    out.extend(module._parameters.values())
    for child in module._modules.values():
        if child is not None:
            _owned_tensors(child, out)


class LinearGaussianPolicy(TensorDictModuleBase):
    """observation -> ``reducer`` -> ``head`` -> (loc, scale) -> action, in one TensorDict module.

    What a ``ProbabilisticTensorDictSequential`` of the three steps computes, with the same
    distribution (:class:`torchrl.modules.IndependentNormal` for diag,
    :class:`torch.distributions.MultivariateNormal` for full) and the same draws, in a single
    ``forward``: at B = 25 the sequence added ~0.4 ms of TensorDict plumbing per call (three
    module dispatches, and a ``TensorDict.from_any`` per output that searches ``sys.path`` for
    pandas) to the controller's ~0.1 ms of arithmetic, on each of the 1000 steps of a batch.

    * Under ``ExplorationType.RANDOM`` (also when none is set) the action is ``dist.rsample()``;
      under any other interaction type it is ``dist.mean`` (= ``loc``: a Gaussian's mean, mode
      and median coincide).
    * Writes ``"loc"``, the scale (``head.scale_key``), the action and, with
      ``return_log_prob``, ``f"{action_key}_log_prob"`` into the input tensordict and returns
      it. The reduced features are never written: their width changes whenever the reducer's
      does, and a TorchRL ``Collector`` preallocates its buffers from the first batch.
    * When the reducer is affine (``reducer.affine_map()``: PCA, rwPCA, pre-PCA, CMI, none), the
      mean is computed as ``phi @ M + c`` with ``M = A K^T`` and ``c = b K^T + k`` composed in
      float64 and cached until a buffer of the reducer or the head is replaced or changed in
      place: one [m, a] product per step instead of the [m, n] projection (a pixelworld batch
      spent ~0.15 s of ~1 s in the projection and its float32 cast of the components). The
      result equals ``head(reducer(phi))`` up to float rounding. Other reducers (kernel rwPCA)
      take the two modules in turn. ``get_dist`` always does.
    * Inside :meth:`fixed` (a Collector's rollout: nothing refits the controller mid-batch) the
      map and the scale row are read once, not checked against the buffers at every step, and
      the outputs are written without TensorDict's checks: same values, bit for bit.
    """

    def __init__(
        self,
        reducer: nn.Module,
        head: LinearGaussianHead,
        observation_key: str = "observation",
        action_key: str = "action",
        return_log_prob: bool = True,
    ) -> None:
        super().__init__()
        self.reducer = reducer
        self.head = head
        self.observation_key = observation_key
        self.action_key = action_key
        self.log_prob_key = f"{action_key}_log_prob" if return_log_prob else None
        self.in_keys = [observation_key]
        self.out_keys = ["loc", head.scale_key, action_key]
        if return_log_prob:
            self.out_keys.append(self.log_prob_key)
        self._mean_map_cache: tuple | None = None
        # (M, c, scale row or L) while fixed (see fixed()); None: checked at every call
        self._fixed: tuple | None = None

    @contextlib.contextmanager
    def fixed(self) -> Iterator[None]:
        """Within, the controller and the reducer are taken as fixed: the composed mean map and
        the scale are read once on entry, not checked against the buffers at every call (a
        quarter of the call's cost at B = 10). For a rollout that nothing refits during
        (``rwdr.builders.RolloutCollector``); refitting inside is not seen until it ends."""
        mapping = self._mean_map()
        previous = self._fixed
        if mapping is not None:
            tril = self.head.scale_tril
            self._fixed = (*mapping, tril.diagonal() if self.head.is_diagonal else tril)
        try:
            yield
        finally:
            self._fixed = previous

    def _mean_map_inputs(self) -> tuple[tuple[torch.Tensor, ...], tuple]:
        reducer = self.reducer
        owned: list = []
        _owned_tensors(reducer, owned)
        tensors = (*(t for t in owned if t is not None), self.head.k, self.head.K)
        try:
            versions = tuple(t._version for t in tensors)
        except RuntimeError:  # inference tensors keep no version counter: never cache
            versions = None
        sizes = (getattr(reducer, "n_features", None), getattr(reducer, "n_components", None))
        return tensors, (sizes, versions)

    def _mean_map(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(M [m, a], c [a])`` with ``loc = phi @ M + c``, or ``None`` (reducer not affine)."""
        tensors, signature = self._mean_map_inputs()
        cached = self._mean_map_cache
        if (
            cached is not None
            and signature[1] is not None
            and cached[1] == signature
            and all(a is b for a, b in zip(cached[0], tensors, strict=True))
        ):
            return cached[2]
        affine = getattr(self.reducer, "affine_map", None)
        mapping = affine() if affine is not None else None
        if mapping is not None:
            A, b = mapping
            K, k = self.head.K, self.head.k
            K64 = K.to(torch.float64)
            M = (A.to(device=K.device, dtype=torch.float64) @ K64.T).to(K.dtype)
            c = b.to(device=K.device, dtype=torch.float64) @ K64.T + k.to(torch.float64)
            mapping = (M, c.to(k.dtype))
        self._mean_map_cache = (tensors, signature, mapping)
        return mapping

    def _loc_and_scale(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fixed = self._fixed
        if (
            fixed is not None
            and observation.ndim == 2
            and observation.shape[-1] == fixed[0].shape[0]
            and observation.is_floating_point()
        ):
            M, c, scale = fixed
            loc = torch.addmm(c, observation.to(M.dtype), M)
            # head.scale_for's expand and copy, of the scale read on entry
            if scale.ndim == 1:
                return loc, scale.expand_as(loc).clone()
            return loc, scale.expand(*loc.shape, scale.shape[-1]).clone()
        mapping = self._mean_map()
        if (
            mapping is None
            or not observation.is_floating_point()
            or observation.shape[-1] != mapping[0].shape[0]
        ):  # the modules in turn (their errors name a wrong width)
            return self.head(self.reducer(observation))
        M, c = mapping
        loc = (
            torch.addmm(c, observation.to(M.dtype), M)
            if observation.ndim == 2
            else (observation.to(M.dtype) @ M + c)
        )
        return loc, self.head.scale_for(loc)

    def _distribution(self, loc: torch.Tensor, scale: torch.Tensor):
        if self.head.is_diagonal:
            return IndependentNormal(loc, scale)
        return torch.distributions.MultivariateNormal(loc, scale_tril=scale)

    def get_dist(self, tensordict: TensorDictBase) -> torch.distributions.Distribution:
        """pi(. | phi~(x)) for the observations in ``tensordict`` (which is not modified)."""
        return self._distribution(*self.head(self.reducer(tensordict.get(self.observation_key))))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc, scale = self._loc_and_scale(tensordict.get(self.observation_key))
        random = interaction_type() in (None, InteractionType.RANDOM)
        diagonal = self.head.is_diagonal
        dist = None
        if not random:
            action = loc  # the mean of either distribution
        elif diagonal:
            # Normal.rsample's own draw, without building the distribution every step
            action = loc + torch.empty_like(loc).normal_() * scale
        else:
            dist = self._distribution(loc, scale)
            action = dist.rsample()
        outputs = [("loc", loc), ("scale" if diagonal else "scale_tril", scale)]
        outputs.append((self.action_key, action))
        if self.log_prob_key is not None:
            dist = dist or self._distribution(loc, scale)
            outputs.append((self.log_prob_key, dist.log_prob(action)))
        if self._fixed is not None and type(tensordict) is TensorDict:
            # unchecked: each output has the observation's leading dims, device and no names
            for key, value in outputs:
                tensordict._set_str(key, value, validated=True, inplace=False, non_blocking=False)
        else:
            for key, value in outputs:
                tensordict.set(key, value)
        return tensordict


def make_policy(
    reducer: nn.Module,
    head: LinearGaussianHead,
    observation_key: str = "observation",
    features_key: str = "features",
    action_key: str = "action",
    return_log_prob: bool = True,
) -> LinearGaussianPolicy:
    """The stochastic policy observation -> phi~ -> (loc, scale) -> action, as a TensorDict module.

    ``observation_key`` -> ``reducer`` -> phi~ -> ``head`` -> ``"loc"`` and ``head.scale_key``
    (``"scale"`` = std for diag, ``"scale_tril"`` for full) -> sampler
    (:class:`torchrl.modules.IndependentNormal` or :class:`torch.distributions.MultivariateNormal`)
    -> ``action_key`` (and ``f"{action_key}_log_prob"`` if ``return_log_prob``); see
    :class:`LinearGaussianPolicy`.

    * Default interaction type RANDOM (samples); under
      ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the action equals ``loc``.
    * Only the fixed-shape keys ``"loc"``, the scale, the action and its log-prob are written into
      the tensordict, never the features (``features_key`` is accepted for compatibility and
      unused): their width changes whenever the reducer's dimension does, and a TorchRL
      ``Collector`` preallocates its buffers from the first batch. Reducer and head are held by
      reference, so refitting them (even with new buffer shapes) shows in the next collected
      batch with no deep copy and no ``update_policy_weights_()`` as long as the collector does
      not move the policy to another device. ``policy.get_dist(td)`` leaves ``td`` unchanged.
    * Actions are not clipped: the environment clips them to its action space.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> policy = make_policy(nn.Identity(), LinearGaussianHead(3, 2))
        >>> td = policy(TensorDict(observation=torch.randn(7, 3), batch_size=[7]))
        >>> sorted(td.keys())
        ['action', 'action_log_prob', 'loc', 'observation', 'scale']
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     td = policy(TensorDict(observation=torch.randn(7, 3), batch_size=[7]))
        >>> bool((td["action"] == td["loc"]).all())
        True
    """
    del features_key  # the features are never written (see above)
    return LinearGaussianPolicy(reducer, head, observation_key, action_key, return_log_prob)
