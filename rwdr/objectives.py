"""Sample weights for REPS and RWR (paper Sec. III-A, Eqs. 4-6), as pure functions and TorchRL
loss modules.

Every REPS advantage used here is affine in the value-function parameters ``v`` (over
``psi = [1, features]``, constant first)::

    delta(v) = b + A v                      (AffineAdvantage.delta)
    g(eta, v) = eta*eps + c.v + eta*log(mean_i exp(delta_i/eta)) + ridge*|v[1:]|^2
                [+ ridge_constant*v[0]^2]   (reps_dual)

* ``bellman_error`` (paper Eq. 5): ``delta_i = r_i + V(x'_i) [0 if x'_i terminal] - V(x_i)``,
  so ``b = r`` and ``A = (1 - terminated) psi' - psi``.
* ``return_to_go_advantage`` (mips sREPS): ``delta_i = Q_i - V(x_i) + mean_j V(x'_j)``, so
  ``b = Q`` and ``A = mean_j psi'_j - psi_i``.
* ``episodic_advantage`` (contextual episodic REPS, tetherball): ``delta_i = J_i - V(s_i)``,
  so ``b = J``, ``A = -psi`` and the dual's extra linear term is ``c = mean_i psi_i``.

One solver, :func:`solve_reps_dual`, minimises the dual (Eq. 6) for all three forms with
``torch.optim.LBFGS(line_search_fn="strong_wolfe")`` in float64, on standardised features and
scaled returns with a small ridge on v, with an exact eta step between L-BFGS rounds, a direct
information projection for constant returns, and a guard that skips weights whose KL or values
are off. docs/method.md, "The dual's numerics", says what each of these does and why
(standardisation and scaling leave the optimal weights unchanged; the ridge moves them slightly).

Examples:
    >>> import torch
    >>> out = REPS(epsilon=0.5).solve(torch.linspace(0.0, 1.0, 50))
    >>> bool(out["skipped"]), abs(out["kl"].item() - 0.5) < 5e-4
    (False, True)
    >>> out["weights"].shape
    torch.Size([50])
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from rwdr.linalg import gram_matrix, symmetric_eigh, with_constant_column

__all__ = [
    "AffineAdvantage",
    "DualSolverOptions",
    "FeatureScaling",
    "REPS",
    "RWR",
    "ALGORITHMS",
    "bellman_error",
    "bellman_error_terms",
    "effective_sample_size",
    "episodic_advantage",
    "episodic_advantage_terms",
    "fit_feature_scaling",
    "make_algorithm",
    "reps_dual",
    "reps_weights",
    "return_to_go_advantage",
    "return_to_go_advantage_terms",
    "rwr_weights",
    "sample_kl",
    "solve_reps_dual",
]

DTYPE = torch.float64
ADVANTAGES = ("return_to_go", "bellman")
_RETURN_CONST_TOL = 1e-12


def _vec(x: torch.Tensor) -> torch.Tensor:
    """``x`` as a float64 vector ([N] or [N, 1] -> [N])."""
    x = torch.as_tensor(x)
    if x.dim() == 2 and x.shape[-1] == 1:
        x = x[:, 0]
    if x.dim() != 1:
        raise ValueError(f"expected a tensor of shape [N] or [N, 1], got {tuple(x.shape)}")
    return x.to(DTYPE)


def _mat(x: torch.Tensor | None, n: int, device: torch.device | None = None) -> torch.Tensor:
    """``x`` as a float64 matrix [N, p] (``None`` -> [N, 0] on ``device``, [N] -> [N, 1])."""
    if x is None:
        return torch.zeros(n, 0, dtype=DTYPE, device=device)
    x = torch.as_tensor(x)
    if x.dim() == 1:
        x = x[:, None]
    if x.dim() != 2 or x.shape[0] != n:
        raise ValueError(f"expected features of shape [{n}, p], got {tuple(x.shape)}")
    return x.to(DTYPE)


# --------------------------------------------------------------------------------------------
# Advantages: delta = b + A v
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AffineAdvantage:
    """An advantage affine in the value parameters: ``delta(v) = b + A v``.

    ``c`` is the dual's optional extra linear term ``c . v`` (contextual episodic form).

    Examples:
        >>> import torch
        >>> adv = AffineAdvantage(torch.tensor([1.0, 2.0]), torch.tensor([[0.0, 1.0], [0.0, -1.0]]))
        >>> adv.delta(torch.tensor([0.0, 0.5])).tolist()
        [1.5, 1.5]
    """

    b: torch.Tensor  # [N]
    A: torch.Tensor  # [N, q]
    c: torch.Tensor | None = None  # [q]

    @property
    def num_samples(self) -> int:
        return self.b.shape[0]

    @property
    def num_params(self) -> int:
        return self.A.shape[1]

    def delta(self, v: torch.Tensor) -> torch.Tensor:
        return self.b + self.A @ v

    def linear_term(self, v: torch.Tensor) -> torch.Tensor:
        if self.c is None:
            return torch.zeros((), dtype=v.dtype, device=v.device)
        return self.c @ v


def bellman_error_terms(
    features: torch.Tensor,
    next_features: torch.Tensor,
    reward: torch.Tensor,
    terminated: torch.Tensor | None = None,
) -> AffineAdvantage:
    """Affine terms of the Bellman error (paper Eq. 5), ``b = r``, ``A = (1 - term) psi' - psi``.

    ``features``/``next_features`` are [N, p] WITHOUT the constant (it is added here).
    """
    r = _vec(reward)
    n = r.shape[0]
    psi = with_constant_column(_mat(features, n))
    psi_next = with_constant_column(_mat(next_features, n))
    if terminated is None:
        alive = torch.ones(n, dtype=DTYPE, device=r.device)
    else:
        alive = 1.0 - _vec(torch.as_tensor(terminated).to(DTYPE))
    return AffineAdvantage(r, alive[:, None] * psi_next - psi)


def bellman_error(
    v: torch.Tensor,
    features: torch.Tensor,
    next_features: torch.Tensor,
    reward: torch.Tensor,
    terminated: torch.Tensor | None = None,
) -> torch.Tensor:
    """Bellman error (paper Eq. 5): ``delta_i = r_i + V(x'_i) (0 if terminal) - V(x_i)``.

    ``V(x) = v . [1, phi(x)]``; ``v`` has ``p + 1`` entries, the constant's first.

    Examples:
        >>> import torch
        >>> x, xn = torch.tensor([[0.0], [1.0]]), torch.tensor([[1.0], [2.0]])
        >>> r, term = torch.tensor([1.0, 1.0]), torch.tensor([False, True])
        >>> bellman_error(torch.tensor([0.5, 2.0]), x, xn, r, term).tolist()
        [3.0, -1.5]
    """
    return bellman_error_terms(features, next_features, reward, terminated).delta(v.to(DTYPE))


def return_to_go_advantage_terms(
    features: torch.Tensor, next_features: torch.Tensor, return_to_go: torch.Tensor
) -> AffineAdvantage:
    """Affine terms of the mips sREPS advantage, ``b = Q``, ``A = mean_j psi'_j - psi_i``."""
    q = _vec(return_to_go)
    n = q.shape[0]
    phi, phi_next = _mat(features, n), _mat(next_features, n)
    A = torch.empty(n, phi.shape[1] + 1, dtype=DTYPE, device=phi.device)
    A[:, 0] = 0.0  # the constant: mean_j 1 - 1
    torch.sub(phi_next.mean(0), phi, out=A[:, 1:])
    return AffineAdvantage(q, A)


def return_to_go_advantage(
    v: torch.Tensor,
    features: torch.Tensor,
    next_features: torch.Tensor,
    return_to_go: torch.Tensor,
) -> torch.Tensor:
    """mips sREPS advantage: ``delta_i = Q_i - V(x_i) + mean_j V(x'_j)``.

    ``Q_i`` is the undiscounted Monte-Carlo return from step i to the episode's end.

    Examples:
        >>> import torch
        >>> x, xn = torch.tensor([[0.0], [1.0]]), torch.tensor([[1.0], [3.0]])
        >>> v, q = torch.tensor([7.0, 1.0]), torch.tensor([2.0, 1.0])
        >>> return_to_go_advantage(v, x, xn, q).tolist()
        [4.0, 2.0]
    """
    return return_to_go_advantage_terms(features, next_features, return_to_go).delta(v.to(DTYPE))


def episodic_advantage_terms(
    returns: torch.Tensor, features: torch.Tensor | None = None
) -> AffineAdvantage:
    """Contextual episodic REPS: ``b = J``, ``A = -psi(s)``, linear term ``c = mean_i psi(s_i)``."""
    j = _vec(returns)
    psi = with_constant_column(_mat(features, j.shape[0], j.device))
    return AffineAdvantage(j, -psi, psi.mean(0))


def episodic_advantage(
    v: torch.Tensor, returns: torch.Tensor, features: torch.Tensor | None = None
) -> torch.Tensor:
    """Contextual episodic advantage ``delta_i = J_i - V(s_i)``.

    Examples:
        >>> import torch
        >>> episodic_advantage(torch.tensor([1.0, 2.0]), torch.tensor([3.0, 3.0]),
        ...                    torch.tensor([[0.0], [1.0]])).tolist()
        [2.0, 0.0]
    """
    return episodic_advantage_terms(returns, features).delta(v.to(DTYPE))


# --------------------------------------------------------------------------------------------
# Dual, weights and their diagnostics
# --------------------------------------------------------------------------------------------
def reps_dual(
    eta: torch.Tensor | float,
    v: torch.Tensor,
    advantage: AffineAdvantage,
    epsilon: float,
    ridge: float = 0.0,
    ridge_constant: float = 0.0,
) -> torch.Tensor:
    """REPS dual (paper Eq. 6, plus the optional linear term and ridge), differentiable.

    ``g(eta, v) = eta*eps + c.v + eta*log(mean_i exp(delta_i/eta)) + ridge*|v[1:]|^2
    + ridge_constant*v[0]^2``, computed with log-sum-exp (``max delta/eta`` subtracted, detached:
    the value does not depend on it).

    Examples:
        >>> import torch
        >>> adv = episodic_advantage_terms(torch.tensor([0.0, 1.0]))
        >>> round(reps_dual(1.0, torch.zeros(1), adv, epsilon=0.1).item(), 5)  # 0.1 + log((1+e)/2)
        0.72011
    """
    v = v.to(DTYPE)
    eta = torch.as_tensor(eta).to(DTYPE)
    z = advantage.delta(v) / eta
    z_max = z.max().detach()
    log_mean_exp = z_max + torch.log(torch.exp(z - z_max).mean())
    g = eta * epsilon + advantage.linear_term(v) + eta * log_mean_exp
    if ridge:
        g = g + ridge * v[1:].pow(2).sum()
    if ridge_constant:
        g = g + ridge_constant * v[0].pow(2)
    return g


def reps_weights(delta: torch.Tensor, eta: torch.Tensor | float) -> torch.Tensor:
    """REPS sample weights ``d_i = exp((delta_i - max delta)/eta)`` (paper Eq. 4).

    Examples:
        >>> import torch, math
        >>> reps_weights(torch.tensor([0.0, 1.0]), 1.0).tolist() == [math.exp(-1.0), 1.0]
        True
    """
    delta = torch.as_tensor(delta).to(DTYPE)
    return torch.exp((delta - delta.max()) / eta)


def sample_kl(weights: torch.Tensor) -> torch.Tensor:
    """Sample KL of the weighted to the uniform distribution (mips ``kl_mle``).

    ``p = d / sum d``; ``KL = sum_i p_i log(N p_i)`` over ``p_i > 1e-10``.

    Examples:
        >>> import torch
        >>> round(sample_kl(torch.tensor([1.0, 0.0])).item(), 6)  # log 2
        0.693147
        >>> sample_kl(torch.ones(5)).item()
        0.0
    """
    d = torch.as_tensor(weights).to(DTYPE)
    p = d / d.sum()
    n = p.numel()
    keep = p > 1e-10
    terms = torch.where(keep, p * torch.log(torch.where(keep, p, 1.0) * n), 0.0)
    if not torch.isfinite(p).all():
        return torch.tensor(float("nan"), dtype=DTYPE, device=p.device)
    return terms.sum()


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    """Effective sample size ``(sum d)^2 / sum d^2``.

    Examples:
        >>> import torch
        >>> effective_sample_size(torch.tensor([1.0, 1.0, 0.0, 0.0])).item()
        2.0
    """
    d = torch.as_tensor(weights).to(DTYPE)
    return d.sum().pow(2) / d.pow(2).sum()


def rwr_weights(returns: torch.Tensor, beta: float = 10.0) -> torch.Tensor:
    """RWR weights (mips RUN_RWR): ``d_i = exp(beta*(Q_i - max Q)/(max Q - min Q))``.

    Constant returns give uniform weights (all 1).

    Examples:
        >>> import torch, math
        >>> w = rwr_weights(torch.tensor([0.0, 5.0, 10.0]), beta=10.0)
        >>> torch.allclose(w, torch.tensor([math.exp(-10.0), math.exp(-5.0), 1.0], dtype=w.dtype))
        True
        >>> rwr_weights(torch.full((3,), 2.0)).tolist()
        [1.0, 1.0, 1.0]
    """
    q = _vec(returns)
    if q.numel() == 0:
        return q.clone()
    q_max, q_min = q.max(), q.min()
    spread = q_max - q_min
    if not spread > 0:  # constant returns (or NaN: propagated below)
        return torch.where(torch.isfinite(q), torch.ones_like(q), torch.nan)
    return torch.exp(beta * (q - q_max) / spread)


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

    max_iter: int = 100
    max_restarts: int = 5
    tolerance_grad: float = 1e-9
    tolerance_change: float = 1e-14
    history_size: int = 100
    eta_min: float = 1e-10
    eta_max: float = 1e10
    precondition: bool = True
    recondition: bool = True
    convergence_tol: float = 1e-6
    max_kl_violation: float = 0.1

    def __post_init__(self) -> None:
        for name in ("max_iter", "history_size"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if not (isinstance(self.max_restarts, int) and self.max_restarts >= 0):
            raise ValueError(f"max_restarts must be an integer >= 0, got {self.max_restarts}")
        for name in ("tolerance_grad", "tolerance_change", "convergence_tol", "max_kl_violation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if not (0 < self.eta_min < self.eta_max < math.inf):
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


# --------------------------------------------------------------------------------------------
# Loss modules
# --------------------------------------------------------------------------------------------
def _result_td(result: dict) -> TensorDict:
    return TensorDict({k: v.detach() for k, v in result.items()}, batch_size=[])


class REPS(LossModule):
    """Relative Entropy Policy Search sample weights (paper Eqs. 4-6) as a TorchRL LossModule.

    ``forward(td)`` solves the step-based dual on a FLAT batch [N] of steps; ``solve(returns,
    features)`` solves the contextual episodic dual. Both build ``delta = b + A v`` and call
    :func:`solve_reps_dual`. The outputs are detached (there is no ``loss*`` key: REPS is not a
    gradient loss) and the input TensorDict is not modified.

    Input keys of ``forward`` (rename with ``set_keys``): ``psi`` [N, p] (features of x, without
    the constant), ``("next", psi)`` [N, p], ``("next", reward)`` [N] or [N, 1] and
    ``("next", terminated)`` [N, 1] (``advantage="bellman"``), ``return_to_go`` [N] or [N, 1]
    (``advantage="return_to_go"``).

    Output keys: ``weights`` [N] (float64; NaN if skipped), ``eta``, ``v`` [p + 1] (original
    feature and return units, constant first), ``dual``, ``kl``, ``ess``, ``skipped``,
    ``converged``, ``grad_max``, ``num_iter`` (see :func:`solve_reps_dual`).

    Args:
        epsilon: KL bound (> 0).
        advantage: ``"return_to_go"`` (mips sREPS, default) or ``"bellman"`` (paper Eq. 5).
        ridge: ridge on the non-constant value coefficients (standardised, scaled units).
        standardize: standardise the features and scale the returns inside the dual.
        ridge_constant: ridge on the constant's coefficient (``None``: ``ridge``); it only
            matters for ``bellman`` with terminal steps (see :func:`solve_reps_dual`).
        feature_tol: relative std below which a feature column counts as constant (dropped).
        solver: how the dual is minimised (:class:`DualSolverOptions`, or a dict of its
            fields; ``None``: the defaults).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> g = torch.Generator().manual_seed(0)
        >>> td = TensorDict({"psi": torch.randn(200, 3, generator=g),
        ...                  "next": {"psi": torch.randn(200, 3, generator=g)},
        ...                  "return_to_go": torch.randn(200, 1, generator=g)}, batch_size=[200])
        >>> out = REPS(epsilon=1.0)(td)
        >>> out["weights"].shape, bool(out["skipped"]), abs(out["kl"].item() - 1.0) < 1e-3
        (torch.Size([200]), False, True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (``set_keys``).

        Attributes:
            psi: features of x (and, under ``"next"``, of x').
            reward: reward, read under ``"next"``.
            terminated: termination flag, read under ``"next"``.
            return_to_go: undiscounted return from the step to the episode's end.
        """

        psi: NestedKey = "psi"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        return_to_go: NestedKey = "return_to_go"

    default_keys = _AcceptedKeys
    out_keys = [
        "weights",
        "eta",
        "v",
        "dual",
        "kl",
        "ess",
        "skipped",
        "converged",
        "grad_max",
        "num_iter",
    ]

    def __init__(
        self,
        epsilon: float = 1.0,
        advantage: str = "return_to_go",
        ridge: float = 1e-3,
        standardize: bool = True,
        *,
        feature_tol: float = 1e-8,
        ridge_constant: float | None = None,
        solver: DualSolverOptions | dict | None = None,
    ) -> None:
        if not epsilon > 0:
            raise ValueError(f"epsilon must be > 0, got {epsilon}")
        if advantage not in ADVANTAGES:
            raise ValueError(f"unknown advantage {advantage!r}; allowed: {list(ADVANTAGES)}")
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        if solver is None:
            solver = DualSolverOptions()
        elif isinstance(solver, dict):
            solver = DualSolverOptions(**solver)  # an unknown name: TypeError naming it
        super().__init__()
        self.epsilon = float(epsilon)
        self.advantage = advantage
        self.ridge = float(ridge)
        self.standardize = bool(standardize)
        self.feature_tol = float(feature_tol)
        self.ridge_constant = ridge_constant
        self.solver = solver

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        k = self.tensor_keys
        if self.advantage == "return_to_go":
            return [k.psi, ("next", k.psi), k.return_to_go]
        return [k.psi, ("next", k.psi), ("next", k.reward), ("next", k.terminated)]

    def _scaling(self, *features: torch.Tensor) -> FeatureScaling:
        if self.standardize:
            return fit_feature_scaling(*features, feature_tol=self.feature_tol)
        return FeatureScaling.identity(features[0].shape[1], features[0].device)

    def _solve(self, advantage: AffineAdvantage, scaling: FeatureScaling) -> TensorDict:
        result = solve_reps_dual(
            advantage,
            self.epsilon,
            ridge=self.ridge,
            ridge_constant=self.ridge_constant,
            scale_returns=self.standardize,
            solver=self.solver,
        )
        result["v"] = scaling.coefficients_to_raw(result["v"])
        return _result_td(result)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Step-based REPS weights for a flat batch of steps (see the class docstring)."""
        k = self.tensor_keys
        psi = torch.as_tensor(tensordict.get(k.psi)).detach()
        if psi.dim() != 2:
            raise ValueError(f"{k.psi!r} must be [N, p] (flatten the batch), got {psi.shape}")
        n = psi.shape[0]
        psi_next = _mat(tensordict.get(("next", k.psi)).detach(), n)
        psi = psi.to(DTYPE)
        scaling = self._scaling(psi, psi_next)
        z, z_next = scaling.transform(psi), scaling.transform(psi_next)
        if self.advantage == "return_to_go":
            q = tensordict.get(k.return_to_go).detach()
            advantage = return_to_go_advantage_terms(z, z_next, q)
        else:
            r = tensordict.get(("next", k.reward)).detach()
            term = tensordict.get(("next", k.terminated), None)
            advantage = bellman_error_terms(z, z_next, r, None if term is None else term.detach())
        return self._solve(advantage, scaling)

    def solve(self, returns: torch.Tensor, features: torch.Tensor | None = None) -> TensorDict:
        """Contextual episodic REPS weights (docs/method.md, "Weights").

        ``g(eta, v) = eta*eps + mean_i V(s_i) + eta*log(mean_i exp((J_i - V(s_i))/eta))``.

        Args:
            returns: episode returns J [N] (or [N, 1]).
            features: optional context features [N, m], without the constant.

        Returns:
            TensorDict (batch_size []) with ``weights`` [N], ``eta``, ``v`` [m + 1], ``dual``,
            ``kl``, ``ess``, ``skipped``, ``converged``, ``grad_max``, ``num_iter``.

        Examples:
            >>> import torch
            >>> returns = torch.randn(100)
            >>> out = REPS(epsilon=1.0).solve(returns)
            >>> bool(out["skipped"]), abs(out["kl"].item() - 1.0) < 1e-3
            (False, True)
        """
        j = _vec(torch.as_tensor(returns).detach())
        phi = _mat(
            None if features is None else torch.as_tensor(features).detach(), j.shape[0], j.device
        )
        scaling = self._scaling(phi)
        return self._solve(episodic_advantage_terms(j, scaling.transform(phi)), scaling)


class RWR(LossModule):
    """Reward-Weighted Regression sample weights (mips RUN_RWR) with the REPS interface.

    ``d_i = exp(beta*(Q_i - max Q)/(max Q - min Q))``; ``eta = (max Q - min Q)/beta`` (the
    temperature in return units, 0 for constant returns).

    Output keys: ``weights`` [N] (float64; NaN if skipped), ``eta``, ``kl``, ``ess``,
    ``skipped`` (only for non-finite values), ``converged`` (always the negation of skipped).

    Examples:
        >>> import torch
        >>> out = RWR(beta=10.0).solve(torch.tensor([0.0, 1.0, 2.0]))
        >>> round(out["eta"].item(), 6), bool(out["skipped"])
        (0.2, False)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (``set_keys``).

        Attributes:
            return_to_go: undiscounted return from the step to the episode's end.
        """

        return_to_go: NestedKey = "return_to_go"

    default_keys = _AcceptedKeys
    out_keys = ["weights", "eta", "kl", "ess", "skipped", "converged"]

    def __init__(self, beta: float = 10.0) -> None:
        if not beta > 0:
            raise ValueError(f"beta must be > 0, got {beta}")
        super().__init__()
        self.beta = float(beta)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        return [self.tensor_keys.return_to_go]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """RWR weights of a flat batch of steps from their ``return_to_go``."""
        return self.solve(tensordict.get(self.tensor_keys.return_to_go))

    def solve(self, returns: torch.Tensor, features: torch.Tensor | None = None) -> TensorDict:
        """RWR weights of returns [N]; ``features`` is accepted for interface parity, unused."""
        q = _vec(torch.as_tensor(returns).detach())
        weights = rwr_weights(q, self.beta)
        eta = (q.max() - q.min()) / self.beta if q.numel() else torch.tensor(float("nan"))
        kl = sample_kl(weights)
        ess = effective_sample_size(weights)
        finite = all(bool(torch.isfinite(x).all()) for x in (weights, eta, kl)) and q.numel() > 0
        if not finite:
            weights = torch.full_like(weights, float("nan"))
        result = {
            "weights": weights,
            "eta": eta.to(DTYPE),
            "kl": kl,
            "ess": ess,
            "skipped": torch.tensor(not finite),
            "converged": torch.tensor(finite),
        }
        return _result_td(result)


ALGORITHMS = {"reps": REPS, "rwr": RWR}


def make_algorithm(name: str, **options) -> REPS | RWR:
    """Build the weighting algorithm ``name`` (``"reps"`` or ``"rwr"``) with ``options``.

    Examples:
        >>> make_algorithm("reps", epsilon=0.5).epsilon
        0.5
        >>> make_algorithm("ddpg")
        Traceback (most recent call last):
        ...
        ValueError: unknown algorithm 'ddpg'; allowed: ['reps', 'rwr']
    """
    try:
        cls = ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; allowed: {sorted(ALGORITHMS)}") from None
    return cls(**options)
