"""The REPS and RWR equations (paper Sec. III-A, Eqs. 4-6) as pure functions.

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

``reps_weights`` is Eq. 4, ``reps_dual`` Eq. 6; :mod:`rwdr.objectives.dual_solver` minimises
the dual.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rwdr.linalg import with_constant_column

DTYPE = torch.float64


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
