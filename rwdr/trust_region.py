"""Trust-region controller refit: the controller that runs keeps KL(new || old) <= a bound.

REPS bounds the KL of its *sample weights* by epsilon, but the weighted maximum-likelihood refit
that follows (on a reducer that was itself just refitted) can move the controller much further:
few effective samples for many coefficients, or a new feature basis. This module projects the
refit back into the trust region (``docs/method.md``, "Trust-region refit").

The projection is an interpolation along one path, with the step chosen by bisection:

1. The old controller is expressed in the *new* features: its means on the batch's states are
   regressed (least squares, uniform weights) on ``[1, phi~_new]``, giving ``(k_p, K_p)``.
   Where the new basis cannot express the old mean map exactly, the residual is the KL the
   start of the path already costs (``kl_start``).
2. The candidate for step ``alpha`` in [0, 1] is
   ``k = k_p + alpha (k_fit - k_p)``, ``K = K_p + alpha (K_fit - K_p)`` and
   ``Sigma = (1 - alpha) Sigma_old + alpha Sigma_fit``.
3. ``alpha`` is the largest step whose mean KL(new || old) over the batch's states is within the
   bound (and, optionally, whose entropy falls by at most ``max_entropy_drop`` nats).

Why this projection: with the old covariance fixed, KL(new || old) splits into a mean term
``0.5 E_x |L_old^-1 (mu_new(x) - mu_old(x))|^2``, quadratic in ``alpha``, and a covariance term
``0.5 sum_j (s_j - 1 - log s_j)`` with ``s_j = 1 - alpha + alpha lambda_j`` (``lambda`` the
eigenvalues of ``Sigma_old^-1 Sigma_fit``), convex in ``alpha``. The KL along the path is
therefore convex, its sublevel set is an interval that contains ``alpha = 0`` whenever the start
is feasible, and bisection finds its end exactly, in closed form per evaluation (no pass over
the data). Linear interpolation keeps Sigma positive definite and diagonal where both ends
are. ``alpha = 1`` is the plain refit (taken whenever it meets the bound), and a fit that equals
the old controller is left unchanged. MORE (Abdolmaleki et al., 2015) and MPO's M-step solve the
same constrained problem through a Lagrangian; the interpolation reaches the bound with one
scalar search and needs no second dual. The entropy bound is MORE's entropy constraint: log det
Sigma along the path is concave in ``alpha`` and 0 at the start, so its feasible set is an
interval from 0 as well.

``step_split="mean_first"`` (``policy.step_split``; ``"joint"``, the default, is the one step
above) gives the mean and Sigma their own steps on the same path: the mean the largest whose
mean term is within the bound (with Sigma_old), then Sigma the largest whose covariance term is
within what the mean left (and within the entropy bound). The two terms add up to the KL, so the
result stays within the bound. With one step for both, an entropy bound that binds also stops
the mean: on tetherball_hard at 0.1 nats the step was about 0.02 and the controller moved by a
KL of 0.01 an iteration against a bound of 0.9 (docs/method.md, "Trust-region refit").

When even ``alpha = 0`` breaks the bound (the new basis cannot express the old controller), no
point of the path is feasible: the step minimising the KL is taken and ``feasible`` is False. The
dimension rule ``dims_rule=controller`` (``rwdr.reducers``) exists so that this does not happen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from rwdr.linalg import with_constant_column
from rwdr.policies import LinearGaussianHead, controller_kl, weighted_ridge_least_squares

STEP_SPLITS = ("joint", "mean_first")  # policy.step_split
BISECTION_STEPS = 60  # halvings of [0, 1]: the step to 1e-18, far below any bound's meaning
STORAGE_RETRIES = 4  # re-aims when rounding to the head's dtype lands past the bound


@dataclass(frozen=True)
class KLPath:
    """KL(new(alpha) || old) and log det Sigma(alpha) - log det Sigma_old along the path.

    ``mean_terms = (q00, q01, q11)``: the mean term is ``0.5 (q00 + 2 alpha q01 + alpha^2 q11)``;
    ``eigenvalues``: those of ``Sigma_old^-1 Sigma_fit``.
    """

    mean_terms: tuple[float, float, float]
    eigenvalues: torch.Tensor

    def scales(self, alpha: float) -> torch.Tensor:
        return (1.0 - alpha) + alpha * self.eigenvalues

    def mean_kl(self, alpha: float) -> float:
        """The mean term at a step ``alpha`` of the mean (Sigma_old's metric)."""
        q00, q01, q11 = self.mean_terms
        return 0.5 * (q00 + 2.0 * alpha * q01 + alpha * alpha * q11)

    def covariance_kl(self, alpha: float) -> float:
        """The covariance term at a step ``alpha`` of Sigma."""
        s = self.scales(alpha)
        return 0.5 * float((s - 1.0 - s.log()).sum())

    def kl(self, alpha: float, alpha_covariance: float | None = None) -> float:
        """KL(new || old) with the mean at ``alpha`` and Sigma at ``alpha_covariance``
        (default: the same step)."""
        alpha_covariance = alpha if alpha_covariance is None else alpha_covariance
        return self.mean_kl(alpha) + self.covariance_kl(alpha_covariance)

    def log_det_change(self, alpha: float) -> float:
        return float(self.scales(alpha).log().sum())


@dataclass(frozen=True)
class TrustRegionStep:
    """What the projection did: the step, the KLs at both ends and at the step, feasibility."""

    alpha: float  # the mean's step (and Sigma's, unless split)
    kl: float  # mean KL(new || old) of the controller that runs (as stored, controller_kl)
    kl_fit: float  # the same for the plain refit (alpha = 1)
    kl_start: float  # the old controller expressed in the new features (alpha = 0)
    feasible: bool  # False: even alpha = 0 breaks the bound (the new basis lost the old map)
    alpha_covariance: float | None = None  # Sigma's step where it differs (step_split)


def _whitening_factor(head: LinearGaussianHead) -> torch.Tensor:
    """Cholesky factor L of Sigma in float64 (diagonal heads keep a diagonal factor)."""
    return head.scale_tril.to(torch.float64)


def project_controller(
    old_loc: torch.Tensor, features: torch.Tensor, ridge: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(k_p [a], K_p [a, n])``: the old means [N, a] regressed on ``[1, features]`` [N, n].

    Uniform weights: the trust region averages the KL uniformly over the batch's states.
    """
    inputs = with_constant_column(features.to(torch.float64))
    uniform = torch.full_like(inputs[:, 0], 1.0 / inputs.shape[0])
    coefficients = weighted_ridge_least_squares(inputs, old_loc, uniform, ridge)
    return coefficients[0], coefficients[1:].T


def kl_path(
    old_loc: torch.Tensor,
    start_loc: torch.Tensor,
    fit_loc: torch.Tensor,
    old_tril: torch.Tensor,
    fit_covariance: torch.Tensor,
) -> KLPath:
    """The KL along the path from ``start`` (alpha = 0) to ``fit`` (alpha = 1), in float64.

    Means [N, a]; ``old_tril`` the old covariance's Cholesky factor [a, a]; ``fit_covariance``
    the refit's Sigma [a, a].
    """
    start_offset = torch.linalg.solve_triangular(old_tril, (start_loc - old_loc).T, upper=False)
    step = torch.linalg.solve_triangular(old_tril, (fit_loc - start_loc).T, upper=False)
    n_states = old_loc.shape[0]
    mean_terms = (
        float(start_offset.pow(2).sum()) / n_states,
        float((start_offset * step).sum()) / n_states,
        float(step.pow(2).sum()) / n_states,
    )
    left = torch.linalg.solve_triangular(old_tril, fit_covariance, upper=False)
    whitened = torch.linalg.solve_triangular(old_tril, left.T, upper=False)
    eigenvalues = torch.linalg.eigvalsh(0.5 * (whitened + whitened.T)).clamp_min(1e-300)
    return KLPath(mean_terms, eigenvalues)


def largest_feasible_step(feasible, steps: int = BISECTION_STEPS) -> float:
    """The end of a feasible interval [0, b] within [0, 1] (``feasible(0)`` assumed True)."""
    if feasible(1.0):
        return 1.0
    low, high = 0.0, 1.0
    for _ in range(steps):
        middle = 0.5 * (low + high)
        if feasible(middle):
            low = middle
        else:
            high = middle
    return low


def minimising_step(function, steps: int = BISECTION_STEPS) -> float:
    """argmin over [0, 1] of a convex scalar function (golden-section search)."""
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    low, high = 0.0, 1.0
    for _ in range(steps):
        a, b = high - ratio * (high - low), low + ratio * (high - low)
        if function(a) <= function(b):
            high = b
        else:
            low = a
    middle = 0.5 * (low + high)
    return min((0.0, middle, 1.0), key=function)


def choose_step(path: KLPath, bound: float, max_entropy_drop: float | None) -> tuple[float, bool]:
    """The step along ``path``: largest within the KL (and entropy) bound; see the module doc."""
    if path.kl(0.0) > bound:
        return minimising_step(path.kl), False

    def feasible(alpha: float) -> bool:
        if path.kl(alpha) > bound:
            return False
        return entropy_within(path, alpha, max_entropy_drop)

    return largest_feasible_step(feasible), True


def entropy_within(path: KLPath, alpha: float, max_entropy_drop: float | None) -> bool:
    return max_entropy_drop is None or -0.5 * path.log_det_change(alpha) <= max_entropy_drop


def choose_split_steps(
    path: KLPath, bound: float, max_entropy_drop: float | None
) -> tuple[float, float, bool]:
    """``(alpha_mean, alpha_covariance, feasible)`` of ``step_split="mean_first"``: the mean's
    largest step within the bound, then Sigma's largest within what is left of it (and the
    entropy bound). Infeasible start: the mean's KL-minimising step, Sigma kept."""
    if path.mean_kl(0.0) > bound:
        return minimising_step(path.mean_kl), 0.0, False
    alpha_mean = largest_feasible_step(lambda alpha: path.mean_kl(alpha) <= bound)
    left = bound - path.mean_kl(alpha_mean)
    alpha_covariance = largest_feasible_step(
        lambda alpha: (
            path.covariance_kl(alpha) <= left and entropy_within(path, alpha, max_entropy_drop)
        )
    )
    return alpha_mean, alpha_covariance, True


@torch.no_grad()
def trust_region_refit(
    head: LinearGaussianHead,
    features: torch.Tensor,
    old_head: LinearGaussianHead,
    old_features: torch.Tensor,
    bound: float,
    max_entropy_drop: float | None = None,
    projection_ridge: float = 1e-10,
    step_split: str = "joint",
) -> TrustRegionStep:
    """Move ``head`` (the plain refit, on ``features``) back within KL(new || old) <= ``bound``.

    ``old_head`` is the controller before the refit and ``old_features`` its features of the
    same states (possibly of another dimension). ``head`` is changed in place to the chosen point
    of the path; see the module docstring for the path, the step and ``step_split``.
    """
    if step_split not in STEP_SPLITS:
        raise ValueError(f"step_split must be one of {STEP_SPLITS}; got {step_split!r}")
    old_loc = old_head(old_features)[0].to(torch.float64)
    fit_loc = head(features)[0].to(torch.float64)
    if features.shape == old_features.shape and torch.equal(features, old_features):
        start_k = old_head.k.to(torch.float64)  # same features: the old map, exactly
        start_K = old_head.K.to(torch.float64)
    else:
        start_k, start_K = project_controller(old_loc, features, projection_ridge)
    start_loc = start_k + features.to(torch.float64) @ start_K.T
    old_tril = _whitening_factor(old_head)
    fit_covariance = head.covariance_matrix.to(torch.float64)
    path = kl_path(old_loc, start_loc, fit_loc, old_tril, fit_covariance)
    fit_k, fit_K = head.k.to(torch.float64), head.K.to(torch.float64)
    old_covariance = old_tril @ old_tril.T
    target = bound
    for _ in range(STORAGE_RETRIES):
        if step_split == "joint":
            alpha, feasible = choose_step(path, target, max_entropy_drop)
            alpha_covariance = alpha
        else:
            alpha, alpha_covariance, feasible = choose_split_steps(path, target, max_entropy_drop)
        if alpha < 1.0 or alpha_covariance < 1.0:
            head.set_parameters(
                start_k + alpha * (fit_k - start_k),
                start_K + alpha * (fit_K - start_K),
                (1.0 - alpha_covariance) * old_covariance + alpha_covariance * fit_covariance,
            )
        # the KL of the stored (float32) controller, which is the one that runs
        kl = float(controller_kl(head, features, old_head, old_features))
        if (alpha == 1.0 and alpha_covariance == 1.0) or not feasible or kl <= bound:
            break
        target -= 2.0 * (kl - bound)  # rounding put it just past the bound: aim below
    return TrustRegionStep(
        alpha=alpha,
        kl=kl,
        kl_fit=path.kl(1.0),
        kl_start=path.kl(0.0),
        feasible=feasible,
        alpha_covariance=None if step_split == "joint" else alpha_covariance,
    )


@dataclass(frozen=True)
class TrustRegion:
    """The refit's trust region: ``policy.kl_bound``, ``policy.max_entropy_drop``, the ridge of
    the old controller's projection onto the new features (``policy.projection_ridge``) and
    whether the mean and Sigma share one step (``policy.step_split``).
    """

    bound: float
    max_entropy_drop: float | None = None
    projection_ridge: float = 1e-10
    step_split: str = "joint"

    def apply(self, head, features, old_head, old_features) -> TrustRegionStep:
        return trust_region_refit(
            head,
            features,
            old_head,
            old_features,
            self.bound,
            self.max_entropy_drop,
            self.projection_ridge,
            self.step_split,
        )


def whitened_means(head: LinearGaussianHead, features: torch.Tensor) -> torch.Tensor:
    """``L^-1 mu(x)`` [N, a] in float64: the controller's means in the metric of its own Sigma,
    where half a squared distance is a KL (what ``dims_rule=controller`` measures)."""
    return whitened(head, head(features)[0])


def whitened(head: LinearGaussianHead, loc: torch.Tensor) -> torch.Tensor:
    """``L^-1 loc`` [N, a] in float64, L the Cholesky factor of ``head``'s Sigma."""
    loc = loc.to(torch.float64)
    return torch.linalg.solve_triangular(_whitening_factor(head), loc.T, upper=False).T
