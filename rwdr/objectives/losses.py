"""The REPS and RWR sample weights as TorchRL loss modules (paper Sec. III-A, Eqs. 4-6).

:class:`REPS` builds the advantage's affine terms (:mod:`rwdr.objectives.equations`) on
standardised features and minimises the dual with :func:`solve_reps_dual`; :class:`RWR` weights
the returns directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from rwdr.objectives.dual_solver import (
    DualSolverOptions,
    FeatureScaling,
    fit_feature_scaling,
    solve_reps_dual,
)
from rwdr.objectives.equations import (
    DTYPE,
    AffineAdvantage,
    _mat,
    _vec,
    bellman_error_terms,
    effective_sample_size,
    episodic_advantage_terms,
    return_to_go_advantage_terms,
    rwr_weights,
    sample_kl,
)
from rwdr.ranges import NO_UPDATE, POSITIVE, Number, OneOf, check_value

ADVANTAGES = ("return_to_go", "bellman")
# What each option allows, declared once: REPS and RWR check their arguments against these
# (rwdr.ranges.check_value) and rwdr.config's AlgoConf fields declare the same objects, so a
# direct call and an algo.* key are refused with the same words.
EPSILON = POSITIVE  # the KL bound
ADVANTAGE = OneOf(ADVANTAGES)
RIDGE = Number(low=0, why=NO_UPDATE)
BETA = POSITIVE  # RWR's temperature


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
        check_value(EPSILON, "epsilon", epsilon)
        check_value(ADVANTAGE, "advantage", advantage)
        check_value(RIDGE, "ridge", ridge)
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
        psi, psi_next = self._step_features(tensordict)
        scaling = self._scaling(psi, psi_next)
        advantage = self._step_advantage(
            tensordict, scaling.transform(psi), scaling.transform(psi_next)
        )
        return self._solve(advantage, scaling)  # the dual's minimiser and its weights

    def _step_features(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``psi`` and ``("next", psi)`` as float64 [N, p]."""
        k = self.tensor_keys
        psi = torch.as_tensor(tensordict.get(k.psi)).detach()
        if psi.dim() != 2:
            raise ValueError(f"{k.psi!r} must be [N, p] (flatten the batch), got {psi.shape}")
        psi_next = _mat(tensordict.get(("next", k.psi)).detach(), psi.shape[0])
        return psi.to(DTYPE), psi_next

    def _step_advantage(
        self, tensordict: TensorDictBase, z: torch.Tensor, z_next: torch.Tensor
    ) -> AffineAdvantage:
        """The affine terms of the configured advantage over the standardised features."""
        k = self.tensor_keys
        if self.advantage == "return_to_go":
            q = tensordict.get(k.return_to_go).detach()
            return return_to_go_advantage_terms(z, z_next, q)
        r = tensordict.get(("next", k.reward)).detach()
        term = tensordict.get(("next", k.terminated), None)
        return bellman_error_terms(z, z_next, r, None if term is None else term.detach())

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
        check_value(BETA, "beta", beta)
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
