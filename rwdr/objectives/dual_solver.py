"""The REPS dual's solver (paper Eq. 6): :func:`solve_reps_dual` and its options.

One solver minimises the dual for all three advantage forms of
:mod:`rwdr.objectives.equations` with ``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` in
float64, on standardised features and scaled returns with a small ridge on v, with an exact eta
step between L-BFGS rounds, a direct information projection for constant returns, and a guard
that skips weights whose KL or values are off. docs/method.md, "The dual's numerics", says what
each of these does and why (standardisation and scaling leave the optimal weights unchanged;
the ridge moves them slightly).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from rwdr.linalg import gram_matrix, symmetric_eigh
from rwdr.objectives.equations import (
    DTYPE,
    AffineAdvantage,
    effective_sample_size,
    reps_dual,
    reps_weights,
    sample_kl,
)
from rwdr.ranges import (
    BOOL,
    COUNT,
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_INTEGER,
    check_fields,
    ranged,
)

_RETURN_CONST_TOL = 1e-12


# --------------------------------------------------------------------------------------------
# Feature standardisation
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FeatureScaling:
    """Per-column standardisation ``z = (phi[:, keep] - mean) / std`` of features [N, p].

    Coefficients ``v_z`` over ``[1, z]`` map to ``v`` over ``[1, phi]`` with
    :meth:`coefficients_to_raw`, so that ``v_z . [1, z(phi)] == v . [1, phi]``.
    """

    mean: torch.Tensor  # [p]
    std: torch.Tensor  # [p], 1 where dropped
    keep: torch.Tensor  # [p] bool

    @classmethod
    def identity(cls, num_features: int, device: torch.device | None = None) -> FeatureScaling:
        return cls(
            torch.zeros(num_features, dtype=DTYPE, device=device),
            torch.ones(num_features, dtype=DTYPE, device=device),
            torch.ones(num_features, dtype=torch.bool, device=device),
        )

    def transform(self, features: torch.Tensor) -> torch.Tensor:
        keep = self.keep
        x = features.to(DTYPE)
        if not bool(keep.all()):
            x = x[:, keep]
        inv_std = 1.0 / self.std[keep]
        return torch.addcmul(-self.mean[keep] * inv_std, x, inv_std)  # (x - mean) / std

    def coefficients_to_raw(self, v_z: torch.Tensor) -> torch.Tensor:
        keep = self.keep
        slopes = v_z[1:] / self.std[keep]
        v = torch.zeros(keep.numel() + 1, dtype=v_z.dtype, device=v_z.device)
        v[1:][keep] = slopes
        v[0] = v_z[0] - (slopes * self.mean[keep]).sum()
        return v


def fit_feature_scaling(*features: torch.Tensor, feature_tol: float = 1e-8) -> FeatureScaling:
    """Standardisation statistics pooled over the rows of all ``features`` ([N_k, p] each).

    Population mean and std per column; a column is dropped (constant on the batch) when its
    std is zero or ``<= feature_tol * |mean|`` (rounding noise on a constant).

    Examples:
        >>> import torch
        >>> s = fit_feature_scaling(torch.tensor([[0.0, 3.0], [2.0, 3.0]]))
        >>> s.mean.tolist(), s.std.tolist(), s.keep.tolist()
        ([1.0, 3.0], [1.0, 1.0], [True, False])
    """
    xs = [f.to(DTYPE) for f in features]
    rows, p = sum(x.shape[0] for x in xs), xs[0].shape[1]
    if rows == 0 or p == 0:
        return FeatureScaling.identity(p, xs[0].device)
    xs = [x for x in xs if x.shape[0] > 0]
    # per-array (Welford) moments, pooled exactly: var = sum_k n_k (var_k + (mean_k - mean)^2)/n
    moments = [(x.shape[0], *torch.var_mean(x, dim=0, correction=0)) for x in xs]
    mean = sum(n_k * m_k for n_k, _, m_k in moments) / rows
    var = sum(n_k * (v_k + (m_k - mean).pow(2)) for n_k, v_k, m_k in moments) / rows
    std = var.sqrt()
    keep = (std > 0) & (std > feature_tol * mean.abs()) & torch.isfinite(std)
    return FeatureScaling(mean, torch.where(keep, std, 1.0), keep)


# --------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------
def _exact_log_eta(
    delta: torch.Tensor, epsilon: float, eta_min: float, eta_max: float, steps: int = 100
) -> float:
    """Free variable ``x`` (``eta = eta_min + exp(x)``) minimising the dual over eta alone.

    ``dg/deta = eps - KL(p_eta || uniform)`` with ``p_eta = softmax(delta/eta)``; the KL falls
    monotonically as eta grows, so the root is found by bisection on ``log eta``.
    """
    log_n = math.log(delta.numel())

    def kl(log_eta: float) -> float:
        z = delta / math.exp(log_eta)
        log_p = z - torch.logsumexp(z, 0)
        return float((log_p.exp() * (log_p + log_n)).sum())

    lo, hi = math.log(eta_min), math.log(eta_max)
    if kl(lo) <= epsilon:
        return math.log(eta_min) - 30.0  # bound inactive: eta at its floor
    if kl(hi) >= epsilon:
        return hi
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if mid == lo or mid == hi:
            # lo and hi are adjacent floats: kl(lo) > epsilon >= kl(hi) always holds, so every
            # step left would set lo or hi to itself; stopping here gives the same result
            # (after about 57 of the 100 steps, for half of a small task's refit time)
            break
        if kl(mid) > epsilon:
            lo = mid
        else:
            hi = mid
    eta = math.exp(0.5 * (lo + hi))
    return math.log(eta - eta_min) if eta > eta_min else math.log(eta_min) - 30.0


def _preconditioner(
    A: torch.Tensor,
    eta: torch.Tensor,
    ridge: float,
    ridge_constant: float,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(H^(-1/2), H^(1/2))`` for the dual's Hessian in v,
    ``H = Cov_p(A)/eta + 2 diag(ridge_constant, ridge, ..., ridge)``, with ``Cov_p`` the
    covariance of the rows of A under the normalised sample weights ``p`` (uniform when
    ``weights`` is None: the Hessian at v = 0)."""
    n, q = A.shape
    if weights is None:
        mean = A.mean(0)
        H = (gram_matrix(A) / n - torch.outer(mean, mean)) / eta
    else:
        p = weights / weights.sum()
        mean = p @ A
        H = (gram_matrix(A * p.sqrt()[:, None]) - torch.outer(mean, mean)) / eta
    H.diagonal().add_(2.0 * ridge)
    H[0, 0] += 2.0 * (ridge_constant - ridge)
    lam, U = symmetric_eigh(0.5 * (H + H.T))
    # (numerically) singular directions get the smallest gain, not the largest: H is zero
    # there (ridge 0, duplicated features), the dual flat up to rounding, and a gain of
    # 1/sqrt(floor) let rounding noise drive v along them and spoil the L-BFGS memory
    lam_max = max(lam.max().item(), 1e-300)
    lam = torch.where(lam > 1e-10 * lam_max, lam, lam_max)
    return (U * lam.rsqrt()) @ U.T, (U * lam.sqrt()) @ U.T


def _information_projection(
    A: torch.Tensor,
    c: torch.Tensor | None,
    P: torch.Tensor | None,
    epsilon: float,
    convergence_tol: float,
    **lbfgs,
) -> tuple[torch.Tensor | None, int]:
    """``(u, iterations)``: ``w = P u`` minimises ``c.w + log(mean_i exp(A_i w))`` (constant
    returns, see the module docstring); ``u`` is ``None`` unless L-BFGS converged (largest
    entry of the gradient ``c + sum_i p_i A_i``, ``p = softmax(A w)``, ``<= convergence_tol``)
    and ``KL(p || uniform) = -min <= epsilon``."""
    n = A.shape[0]
    u = torch.zeros(A.shape[1], dtype=A.dtype, device=A.device, requires_grad=True)

    def closure() -> torch.Tensor:
        u.grad = None
        w = u if P is None else P @ u
        f = torch.logsumexp(A @ w, 0) - math.log(n)
        if c is not None:
            f = f + c @ w
        f.backward()
        return f

    opt = torch.optim.LBFGS([u], lr=1.0, line_search_fn="strong_wolfe", **lbfgs)
    opt.step(closure)
    f = closure().detach()
    with torch.no_grad():
        w = u if P is None else P @ u
        grad_w = A.T @ torch.softmax(A @ w, 0) + (0.0 if c is None else c)
    iterations = opt.state[u].get("n_iter", 0)
    ok = bool(torch.isfinite(u).all() and torch.isfinite(f) and f >= -epsilon)
    if ok and bool(grad_w.abs().max() <= convergence_tol):
        return u.detach(), iterations
    return None, iterations


@dataclass(frozen=True)
class DualSolverOptions:
    """How :func:`solve_reps_dual` minimises the dual: one home for its budgets and tolerances
    (Hydra: ``algo.solver.*``). None of them changes the optimum, only how it is reached.

    Attributes:
        max_iter: L-BFGS iterations per round (``int(1.25 * max_iter) + 1`` evaluations).
        max_restarts: further rounds (fresh history, exact eta) while the dual still falls.
        tolerance_grad: a round stops once the largest gradient entry is below this.
        tolerance_change: ... or once a step changes the (scaled) dual by less than this.
        history_size: L-BFGS memory.
        eta_min: floor of eta (scaled units): keeps ``delta / eta`` finite when the KL bound
            is inactive.
        eta_max: ceiling of eta (scaled units).
        precondition: whiten v with the dual's Hessian at uniform weights.
        recondition: re-whiten at the current weights after a round that ran out of budget.
        convergence_tol: ``converged`` reports the largest gradient entry below this.
        max_kl_violation: the guard skips weights whose KL exceeds ``eps * (1 + this)``.

    Examples:
        >>> DualSolverOptions(max_iter=20).max_iter
        20
        >>> DualSolverOptions(max_iter=0)
        Traceback (most recent call last):
        ...
        ValueError: max_iter must be a positive integer, got 0
    """

    max_iter: int = ranged(POSITIVE_INTEGER, 100)
    max_restarts: int = ranged(COUNT, 5)
    tolerance_grad: float = ranged(NON_NEGATIVE, 1e-9)
    tolerance_change: float = ranged(NON_NEGATIVE, 1e-14)
    history_size: int = ranged(POSITIVE_INTEGER, 100)
    eta_min: float = ranged(POSITIVE, 1e-10)
    eta_max: float = ranged(POSITIVE, 1e10)
    precondition: bool = ranged(BOOL, True)
    recondition: bool = ranged(BOOL, True)
    convergence_tol: float = ranged(NON_NEGATIVE, 1e-6)
    max_kl_violation: float = ranged(NON_NEGATIVE, 0.1)

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.eta_min < self.eta_max:
            raise ValueError(
                f"eta_min and eta_max must satisfy 0 < eta_min < eta_max < inf, got "
                f"{self.eta_min} and {self.eta_max}"
            )

    @property
    def lbfgs(self) -> dict:
        """The keyword options of one ``torch.optim.LBFGS`` round."""
        return dict(
            max_iter=self.max_iter,
            max_eval=int(self.max_iter * 1.25) + 1,
            tolerance_grad=self.tolerance_grad,
            tolerance_change=self.tolerance_change,
            history_size=self.history_size,
        )


def _with_autograd(fn):
    """Run ``fn`` with autograd on, also when called under ``no_grad`` or ``inference_mode``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with torch.inference_mode(False), torch.enable_grad():
            return fn(*args, **kwargs)

    return wrapper


def _autograd_usable(t: torch.Tensor) -> torch.Tensor:
    return t.clone() if t.is_inference() else t


@_with_autograd
def solve_reps_dual(
    advantage: AffineAdvantage,
    epsilon: float,
    *,
    ridge: float = 1e-3,
    ridge_constant: float | None = None,
    scale_returns: bool = True,
    solver: DualSolverOptions = DualSolverOptions(),
) -> dict:
    """Minimise the REPS dual over (eta, v) with torch L-BFGS (strong Wolfe), float64.

    See the module docstring for the return scaling, ridge, eta parametrisation and guard.
    ``ridge_constant`` is the ridge on the constant's coefficient ``v[0]`` (``None``: the same
    as ``ridge``). For ``return_to_go`` and the episodic form ``v[0]`` cancels out of the dual
    (its gradient is exactly 0, it stays 0), so it only matters for ``bellman`` with terminal
    transitions: there the constant feature's matching constraint cannot hold (terminal rows
    have ``V(x') = 0``), the unregularised dual has no finite minimiser (``v[0] -> +inf`` drives
    the terminal samples' weights to 0) and L-BFGS does not converge.

    ``solver`` (:class:`DualSolverOptions`) sets how. L-BFGS runs up to ``max_iter`` iterations
    and stops when the largest gradient entry is
    ``<= tolerance_grad`` or a step changes the dual (scaled units) by less than
    ``tolerance_change``. After each run eta is set to its exact minimiser for the current v
    (bisection of ``KL(eta) = eps``; kept only if the dual does not rise), then L-BFGS is
    restarted with a fresh history, up to ``max_restarts`` times, while the gradient is above
    ``tolerance_grad`` and the last round still lowered the dual. With ``recondition`` a
    restart after a round that ran out of its budget (``max_iter`` iterations or
    ``int(1.25 * max_iter) + 1`` evaluations) first re-whitens v with the Hessian at the
    current weights (see ``precondition``): once the weights concentrate, the uniform-weight
    whitening no longer fits the Hessian (docs/method.md, "Weights").

    ``precondition``: L-BFGS runs on ``u`` with ``v = P u``, ``P = H^(-1/2)`` for the dual's
    Hessian in v at uniform weights and the initial eta, ``H = Cov(A)/eta_0 + 2 diag(ridge)``
    (eigenvalues below 1e-10 of the largest replaced by the largest). A fixed invertible change
    of variables: the minimiser is the same, the conditioning much better with correlated
    features (e.g. image pixels). The gradient tolerances above apply to ``u``; ``grad_max`` is
    reported in (x, v).

    Autograd is switched on inside, so it may be called under ``torch.no_grad()`` or
    ``torch.inference_mode()``.

    Returns a dict of detached float64 tensors: ``weights`` [N] (NaN when skipped), ``eta``,
    ``v`` [q] (original units), ``dual`` (original units, ridge included), ``kl``, ``ess``,
    ``skipped`` (bool), ``converged`` (bool: largest gradient entry, in the scaled units,
    ``<= convergence_tol``), ``grad_max`` (that entry), ``num_iter`` (L-BFGS iterations).

    Examples:
        >>> import torch
        >>> from rwdr.objectives.equations import episodic_advantage_terms
        >>> returns = torch.randn(100, generator=torch.Generator().manual_seed(0))
        >>> adv = episodic_advantage_terms(returns)
        >>> out = solve_reps_dual(adv, epsilon=1.0)
        >>> bool(out["skipped"]), abs(out["kl"].item() - 1.0) < 1e-3
        (False, True)
    """
    b = _autograd_usable(advantage.b.detach().to(DTYPE))
    A = _autograd_usable(advantage.A.detach().to(DTYPE))
    c = None if advantage.c is None else _autograd_usable(advantage.c.detach().to(DTYPE))
    n, q = A.shape
    if b.shape[0] != n or (c is not None and c.shape[0] != q):
        raise ValueError("inconsistent shapes in the affine advantage")
    inputs_finite = bool(torch.isfinite(b).all() and torch.isfinite(A).all())
    inputs_finite = inputs_finite and (c is None or bool(torch.isfinite(c).all()))

    returns = _scaled_returns(b, scale_returns)
    dual = _ScaledDual(
        AffineAdvantage(returns.b, A, c),
        epsilon,
        ridge,
        ridge if ridge_constant is None else ridge_constant,
        solver.eta_min,
        solver.eta_max,
    )
    # the free variables: x = log(eta - eta_min) first, then u with v = P u
    params = torch.zeros(q + 1, dtype=DTYPE, device=b.device)
    params[0] = returns.log_eta_start
    params.requires_grad_(True)
    if solver.precondition and inputs_finite and n > 1 and q > 1:
        dual.whiten(dual.eta_of(params[0].detach()))

    num_iter = 0
    lbfgs = solver.lbfgs
    projection = None
    if returns.constant and inputs_finite and n > 1:
        projection, num_iter = _information_projection(
            A, c, dual.P, epsilon, solver.convergence_tol, **lbfgs
        )
    if projection is not None:  # bound inactive: eta at its floor, v = eta w
        with torch.no_grad():
            params[0] = math.log(solver.eta_min) - 30.0
            params[1:] = dual.eta_of(params[0]) * projection
    elif inputs_finite and n > 0:
        num_iter = _lbfgs_rounds(dual, params, lbfgs, solver.max_restarts, solver.recondition)
    if inputs_finite and n > 0:
        grad_max = dual.grad_max(params)
    else:
        grad_max = torch.tensor(math.nan, dtype=DTYPE, device=b.device)
    return _dual_result(
        dual,
        params,
        returns,
        n,
        inputs_finite,
        solver.max_kl_violation,
        grad_max,
        num_iter,
        solver.convergence_tol,
    )


@dataclass(frozen=True)
class _ScaledReturns:
    """The advantage's returns as the dual sees them: ``b = scale * b_s + shift``."""

    b: torch.Tensor  # b_s
    scale: torch.Tensor
    shift: torch.Tensor
    constant: bool  # all returns equal (up to _RETURN_CONST_TOL): the KL bound is inactive
    log_eta_start: float  # where x = log(eta - eta_min) starts


def _scaled_returns(b: torch.Tensor, scale_returns: bool) -> _ScaledReturns:
    """Standardised returns (``scale_returns`` or constant returns) or the returns as they are;
    the optimum in v and eta / scale is the same, and L-BFGS needs the unit scale."""
    n = b.shape[0]
    zero = torch.zeros((), dtype=DTYPE, device=b.device)
    b_mean = b.mean() if n else zero
    b_std = b.std(correction=0) if n else zero
    constant = n == 0 or not bool(b_std > _RETURN_CONST_TOL * b.abs().max())
    if scale_returns or constant:
        scale = zero + 1.0 if constant else b_std
        b_s = torch.zeros_like(b) if constant else (b - b_mean) / b_std
        return _ScaledReturns(b_s, scale, b_mean, constant, 0.0)
    log_eta_start = math.log(b_std.item()) if b_std.item() > 0 else 0.0
    return _ScaledReturns(b, zero + 1.0, zero, constant, log_eta_start)


class _ScaledDual:
    """The dual in the solver's variables: ``eta = eta_min + exp(x)`` (x clamped at
    log(eta_max)) and ``v = P u`` (``P`` the whitening, or the identity before :meth:`whiten`)."""

    def __init__(self, problem, epsilon, ridge, ridge_constant, eta_min, eta_max):
        self.problem = problem
        self.epsilon, self.ridge, self.ridge_constant = epsilon, ridge, ridge_constant
        self.eta_min, self.eta_max = eta_min, eta_max
        self.log_eta_max = math.log(eta_max)
        self.P = None

    def eta_of(self, x: torch.Tensor) -> torch.Tensor:
        return self.eta_min + torch.exp(x.clamp(max=self.log_eta_max))

    def v_of(self, u: torch.Tensor) -> torch.Tensor:
        return u if self.P is None else self.P @ u

    def whiten(self, eta: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        """Set ``P = H^(-1/2)`` for the Hessian in v at ``weights`` (uniform: None); returns
        ``P^-1``."""
        self.P, P_inv = _preconditioner(
            self.problem.A, eta, self.ridge, self.ridge_constant, weights
        )
        return P_inv

    def value(self, eta: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return reps_dual(eta, v, self.problem, self.epsilon, self.ridge, self.ridge_constant)

    def closure(self, params: torch.Tensor):
        def evaluate() -> torch.Tensor:
            if params.grad is not None:
                params.grad = None
            g = self.value(self.eta_of(params[0]), self.v_of(params[1:]))
            g.backward()
            return g

        return evaluate

    def grad_max(self, params: torch.Tensor) -> torch.Tensor:
        """The largest gradient entry in the dual's own variables (x, v), for the report."""
        xv = torch.cat([params.detach()[:1], self.v_of(params.detach()[1:])]).requires_grad_(True)
        self.value(self.eta_of(xv[0]), xv[1:]).backward()
        return xv.grad.abs().max()


def _lbfgs_rounds(
    dual: _ScaledDual, params: torch.Tensor, lbfgs: dict, max_restarts: int, recondition: bool
) -> int:
    """L-BFGS rounds on ``params`` with an exact eta step after each, restarted while the dual
    still falls (see :func:`solve_reps_dual`); returns the L-BFGS iterations."""
    closure = dual.closure(params)
    num_iter, previous = 0, math.inf
    crawled = False  # the last round ended on its budget of iterations or evaluations
    for _ in range(max_restarts + 1):
        if recondition and dual.P is not None and crawled:
            # the whitening no longer fits the Hessian (the weights have concentrated
            # since it was computed): whiten with the one at the current weights
            with torch.no_grad():
                v_now, eta_now = dual.v_of(params[1:]), dual.eta_of(params[0])
                weights_now = reps_weights(dual.problem.delta(v_now), eta_now)
                P_inv = dual.whiten(eta_now, weights_now)
                params[1:] = P_inv @ v_now
        opt = torch.optim.LBFGS([params], lr=1.0, line_search_fn="strong_wolfe", **lbfgs)
        opt.step(closure)
        round_iterations = opt.state[params].get("n_iter", 0)
        # the round ended on its budget (iterations or function evaluations), not on a
        # tolerance: L-BFGS was still making progress, slowly
        evaluations = opt.state[params].get("func_evals", 0)
        crawled = round_iterations >= lbfgs["max_iter"] or evaluations >= lbfgs["max_eval"]
        num_iter += round_iterations
        value = closure().item()
        if math.isfinite(value) and torch.isfinite(params).all():
            value = _exact_eta_step(dual, params, closure, value)
        grad_u = params.grad.abs().max().item()
        if not (math.isfinite(value) and torch.isfinite(params).all() and math.isfinite(grad_u)):
            break
        if grad_u <= lbfgs["tolerance_grad"] or not previous - value > lbfgs["tolerance_change"]:
            break
        previous = value
    return num_iter


def _exact_eta_step(dual: _ScaledDual, params: torch.Tensor, closure, value: float) -> float:
    """eta set to its exact minimiser for the current v, kept only if the dual does not rise:
    escapes eta ~ eta_min, where the x-gradient exp(x) (eps - KL) vanishes even when KL > eps."""
    with torch.no_grad():
        x_old = params[0].item()
        delta = dual.problem.delta(dual.v_of(params[1:]))
        params[0] = _exact_log_eta(delta, dual.epsilon, dual.eta_min, dual.eta_max)
    polished = closure().item()
    if not polished <= value:
        with torch.no_grad():
            params[0] = x_old
        polished = closure().item()
    return polished


def _dual_result(
    dual, params, returns, n, inputs_finite, max_kl_violation, grad_max, num_iter, convergence_tol
) -> dict:
    """The solution in the original units, with the guard: non-finite values or a KL past
    ``epsilon * (1 + max_kl_violation)`` skip the weights (NaN)."""
    device = params.device
    with torch.no_grad():
        t = params.detach()
        eta_s = dual.eta_of(t[0])
        v_s = dual.v_of(t[1:])
        if n > 0 and inputs_finite:
            dual_s = dual.value(eta_s, v_s)
            weights = reps_weights(dual.problem.delta(v_s), eta_s)
        else:
            dual_s = torch.tensor(math.nan, dtype=DTYPE, device=device)
            weights = torch.full((n,), float("nan"), dtype=DTYPE, device=device)
        kl = sample_kl(weights)
        ess = effective_sample_size(weights)
        eta = returns.scale * eta_s
        v = returns.scale * v_s
        dual_value = returns.scale * dual_s + returns.shift
        finite = all(bool(torch.isfinite(x).all()) for x in (eta, v, dual_value, weights, kl))
        within_kl = bool(kl <= dual.epsilon * (1.0 + max_kl_violation)) if finite else False
        skipped = not (finite and within_kl and n > 0)
        if skipped:
            weights = torch.full_like(weights, float("nan"))
    return {
        "weights": weights,
        "eta": eta,
        "v": v,
        "dual": dual_value,
        "kl": kl,
        "ess": ess,
        "skipped": torch.tensor(skipped),
        "converged": torch.tensor(bool(grad_max <= convergence_tol) and not skipped),
        "grad_max": grad_max,
        "num_iter": torch.tensor(num_iter),
    }
