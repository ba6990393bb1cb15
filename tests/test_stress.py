"""Numerical stress for REPS, RWR and the reducers on realistic batches.

Stress cases (issue): returns scaled by 1e-6 and by 1e6, constant returns, a single episode,
every sample duplicated, a rank-deficient feature matrix (of 30 columns: 12 kept, 6 copies,
6 linear combinations of them, 6 all zero; rank 12). They are applied to a pixelworld-like
step batch (25 episodes of up to 40 steps, 30 features plus the time features the trainer
adds) for the step-based forms, and to a tetherball-like episodic batch (450 episodes, 20
context variables) for ``REPS.solve``; each is solved with the guarded default
(``standardize=True``) and the unguarded variant (``standardize=False``), then every reducer
is fitted with the weights.

Oracles, independent of the solver: the sample KL and RWR weights recomputed in numpy; the
duality gap of the returned (eta, v, weights), recomputed in numpy from the raw batch (weak
duality: ``g(eta, v) >= sum_i p_i b_i - sum_k (c + A^T p)_k^2 / (4 ridge)`` for every p with
``KL(p) <= eps``, equality only at the optimum of the ridge-regularised dual); scipy's
information projection for constant returns; exact invariances (return scale, duplication,
zero/duplicated feature columns); numpy ranks and orthonormality for the reducers.

The guard (``skipped``) is allowed only for non-finite inputs or a KL violation; none of these
batches has either, so every result here must come back not skipped.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from scipy.optimize import linprog, minimize
from scipy.special import logsumexp
from tensordict import TensorDict

from rwdr.objectives import REPS, RWR
from rwdr.reducers import make_reducer
from rwdr.refit import time_features

torch.set_num_threads(1)

EPSILON = 1.0  # pixelworld's KL bound
EPSILON_EPISODIC = 0.9  # tetherball's
RIDGE = 1e-3  # REPS default
KL_RTOL = 1e-3
# duality gap in units of the returns' standard deviation (1 for constant returns): 1e-10 or
# less on well-conditioned batches, 2e-5 on the stiffest that passes (constant bellman rewards,
# eta ~ 1e-7 in those units); the failures found were 2e-2 and more
GAP_TOL = 1e-4
HORIZON, EPISODES, WIDTH = 40, 25, 30
CASES = ["x1", "x1e-6", "x1e6", "constant", "single_episode", "duplicated", "rank_deficient"]
SCALES = {"x1e-6": 1e-6, "x1e6": 1e6}
CONSTANT = -2.5
LANDMARKS = 200  # kpca landmarks (default 1000): keeps the file fast


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------
@functools.cache
def rollouts(seed: int, episodes: int = EPISODES) -> dict[str, torch.Tensor]:
    """Flat steps of ``episodes`` noisy goal-seeking walks in [0,1]^2 seen through 30 RBF
    "pixels" (float32 with noise, like an observation); reward -dist(goal), +1 and termination
    when the goal is reached, truncation at ``HORIZON``. Returns are float64."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(WIDTH, 2, generator=g)
    goal = torch.tensor([0.9, 0.8])
    keys = ("obs", "next_obs", "reward", "terminated", "step", "episode")
    parts: dict[str, list] = {k: [] for k in keys}
    for e in range(episodes):
        x = torch.rand(2, generator=g)
        xs = [x]
        for _ in range(HORIZON):
            drift = 0.012 * (goal - x) / (goal - x).norm()
            x = (x + drift + 0.03 * torch.randn(2, generator=g)).clamp(0, 1)
            xs.append(x)
            if (x - goal).norm() < 0.1:
                break
        xs = torch.stack(xs)
        steps = len(xs) - 1
        feats = torch.exp(-((xs[:, None] - centres) ** 2).sum(-1) / (2 * 0.2**2))
        feats = feats + 0.01 * torch.randn(feats.shape, generator=g)
        reward = -(xs[1:] - goal).norm(dim=-1).double()
        terminated = torch.zeros(steps, dtype=torch.bool)
        if (xs[-1] - goal).norm() < 0.1:
            reward[-1] += 1.0
            terminated[-1] = True
        for key, value in zip(
            keys,
            (
                feats[:-1],
                feats[1:],
                reward,
                terminated,
                torch.arange(steps),
                torch.full((steps,), e),
            ),
            strict=True,
        ):
            parts[key].append(value)
    out = {k: torch.cat(v) for k, v in parts.items()}
    out["return_to_go"] = torch.cat([r.flip(0).cumsum(0).flip(0) for r in parts["reward"]])
    return out


def rank_deficient(features: torch.Tensor) -> torch.Tensor:
    """[N, m] -> [N, m] of rank 2m/5: the first 2m/5 columns, m/5 copies of some of them, m/5
    linear combinations of others, m/5 zero columns (m = 30: 12, 6, 6, 6)."""
    k = features.shape[1] // 5
    mix = torch.randn(k, k, generator=torch.Generator().manual_seed(5), dtype=features.dtype)
    zeros = torch.zeros(features.shape[0], features.shape[1] - 4 * k, dtype=features.dtype)
    return torch.cat(
        [features[:, : 2 * k], features[:, :k], features[:, k : 2 * k] @ mix, zeros], 1
    )


def stressed(case: str, seed: int = 0) -> dict[str, torch.Tensor]:
    d = dict(rollouts(seed))
    if case in SCALES:
        d["reward"], d["return_to_go"] = (
            d["reward"] * SCALES[case],
            d["return_to_go"] * SCALES[case],
        )
    elif case == "constant":  # each advantage reads its own key: both constant
        d["reward"] = torch.full_like(d["reward"], CONSTANT)
        d["return_to_go"] = torch.full_like(d["return_to_go"], CONSTANT)
    elif case == "single_episode":  # the first full-length (truncated) episode
        lengths = torch.bincount(d["episode"])
        keep = d["episode"] == int(torch.nonzero(lengths == HORIZON)[0])
        d = {k: v[keep] for k, v in d.items()}
    elif case == "duplicated":
        d = {k: torch.cat([v, v]) for k, v in d.items()}
    elif case == "rank_deficient":
        d["obs"], d["next_obs"] = rank_deficient(d["obs"]), rank_deficient(d["next_obs"])
    return d


def dual_input(d: dict[str, torch.Tensor]) -> TensorDict:
    """The REPS input as ``RefitStepper._refit`` builds it (identity reducer, time features)."""
    n = d["obs"].shape[0]
    psi = torch.cat([d["obs"], time_features(d["step"], HORIZON)], -1)
    psi_next = torch.cat([d["next_obs"], time_features(d["step"] + 1, HORIZON)], -1)
    nxt = TensorDict(
        psi=psi_next,
        reward=d["reward"][:, None],
        terminated=d["terminated"][:, None],
        batch_size=[n],
    )
    return TensorDict(psi=psi, return_to_go=d["return_to_go"][:, None], next=nxt, batch_size=[n])


@functools.cache
def contexts(seed: int = 0, n: int = 450) -> tuple[torch.Tensor, torch.Tensor]:
    """Tetherball-like episodic batch: 20 context variables, 8 of them redundant (functions of
    the others, like the paddle pose of the joints), and a skewed return."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(n, 12, generator=g, dtype=torch.float64)
    redundant = torch.tanh(base[:, :4] @ torch.randn(4, 8, generator=g, dtype=torch.float64))
    s = torch.cat([base, redundant], 1)
    target = torch.randn(20, generator=g, dtype=torch.float64)
    j = -((s @ target) / 4 - 1).abs() + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)
    return j, s


def stressed_contexts(case: str) -> tuple[torch.Tensor, torch.Tensor]:
    j, s = contexts()
    if case in SCALES:
        return j * SCALES[case], s
    if case == "constant":
        return torch.full_like(j, CONSTANT), s
    if case == "single_episode":
        return j[:1], s[:1]
    if case == "duplicated":
        return j.repeat(2), s.repeat(2, 1)
    if case == "rank_deficient":
        return j, rank_deficient(s)
    return j, s


# --------------------------------------------------------------------------------------------
# Independent numpy oracles
# --------------------------------------------------------------------------------------------
def kl_numpy(w: np.ndarray) -> float:
    p = w / w.sum()
    p = p[p > 1e-10]
    return float(np.sum(p * np.log(len(w) * p)))


def normalised(w) -> np.ndarray:
    w = np.asarray(w, dtype=np.float64)
    return w / w.sum()


def assert_weights_close(w1, w2, rtol: float) -> None:
    p1, p2 = normalised(w1), normalised(w2)
    np.testing.assert_allclose(p1, p2, rtol=0, atol=rtol * p2.max())


def dual_terms(kind: str, standardize: bool, d=None, ctx=None):
    """numpy ``(b, A, c, to_scaled_v)`` of the dual as the module poses it (features
    standardised pooled over psi and psi' or over the contexts, constant columns dropped).
    ``to_scaled_v`` maps a reported raw ``v`` to the standardised features' coefficients."""
    if kind == "episodic":
        b, arrays = ctx[0].double().numpy(), [ctx[1].double().numpy()]
    else:
        td = dual_input(d)
        key = "return_to_go" if kind == "return_to_go" else ("next", "reward")
        b = td[key].double().numpy()[:, 0]
        arrays = [td["psi"].double().numpy(), td["next", "psi"].double().numpy()]
    p = arrays[0].shape[1]
    mu, sd, keep = np.zeros(p), np.ones(p), np.ones(p, dtype=bool)
    if standardize:
        pooled = np.concatenate(arrays, 0)
        mu, sd = pooled.mean(0), pooled.std(0)
        keep = (sd > 0) & (sd > 1e-8 * np.abs(mu))
        sd = np.where(keep, sd, 1.0)
    z = [np.hstack([np.ones((len(a), 1)), (a - mu)[:, keep] / sd[keep]]) for a in arrays]
    if kind == "episodic":
        A, c = -z[0], z[0].mean(0)
    elif kind == "return_to_go":
        A, c = z[1].mean(0) - z[0], np.zeros(z[0].shape[1])
    else:
        alive = 1.0 - d["terminated"].double().numpy()
        A, c = alive[:, None] * z[1] - z[0], np.zeros(z[0].shape[1])

    def to_scaled_v(v):
        v = np.asarray(v, dtype=np.float64)
        return np.concatenate([[v[0] + np.sum(v[1:][keep] * mu[keep])], v[1:][keep] * sd[keep]])

    return b, A, c, to_scaled_v


def return_units(b: np.ndarray, standardize: bool) -> tuple[float, float]:
    """(scale, shift) of the dual's return units: the module centres and scales b when
    standardising, and centres constant b in both variants."""
    s = float(b.std())
    constant = not s > 1e-12 * np.abs(b).max()
    if constant:
        return 1.0, float(b.mean())
    return (s, float(b.mean())) if standardize else (1.0, 0.0)


def duality_gap(out, kind, standardize, eps, ridge=RIDGE, d=None, ctx=None):
    """(gap in units of std(b), the dual recomputed from eta and v, the reported dual), all in
    those units. Weak duality makes the gap >= 0 for KL(p) <= eps; it is 0 at the optimum."""
    b, A, c, to_scaled_v = dual_terms(kind, standardize, d, ctx)
    scale, shift = return_units(b, standardize)
    unit = float(b.std()) or 1.0  # the gap is reported in units of std(b)
    b_s = (b - shift) / scale
    eta = out["eta"].item() / scale
    v = to_scaled_v(out["v"].numpy()) / scale
    z = (b_s + A @ v) / eta
    g = eta * eps + c @ v + eta * (logsumexp(z) - math.log(len(b))) + ridge * np.sum(v**2)
    p = normalised(out["weights"].numpy())
    m = c + A.T @ p
    primal = p @ b_s - np.sum(m**2) / (4 * ridge)
    reported = (out["dual"].item() - shift) / scale
    return (g - primal) * scale / unit, g, reported


def information_projection(A: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, float]:
    """scipy: p = softmax(A w), w minimising c.w + log mean exp(A w); and KL(p) = -min."""
    n = len(A)

    def f(w):
        y = A @ w
        lse = logsumexp(y)
        return lse - math.log(n) + c @ w, A.T @ np.exp(y - lse) + c

    res = minimize(
        f,
        np.zeros(A.shape[1]),
        jac=True,
        method="L-BFGS-B",
        options=dict(maxiter=20000, ftol=1e-16, gtol=1e-12, maxcor=50),
    )
    assert np.abs(res.jac).max() < 1e-6, "oracle did not converge"
    y = A @ res.x
    return np.exp(y - y.max()), -float(res.fun)


# --------------------------------------------------------------------------------------------
# Solves, cached: the reducer tests reuse them
# --------------------------------------------------------------------------------------------
@functools.cache
def step_result(case: str, advantage: str, standardize: bool, ridge: float = RIDGE):
    reps = REPS(epsilon=EPSILON, advantage=advantage, standardize=standardize, ridge=ridge)
    return reps(dual_input(stressed(case)))


@functools.cache
def episodic_result(case: str, standardize: bool):
    j, s = stressed_contexts(case)
    return REPS(epsilon=EPSILON_EPISODIC, standardize=standardize).solve(j, s)


@functools.cache
def rwr_result(case: str):
    return RWR(beta=10.0)(dual_input(stressed(case)))


def assert_valid_weights(out, n: int, epsilon: float | None) -> None:
    """Finite, non-negative, max exactly 1 (d = exp((delta - max)/eta)), the reported KL and
    ESS equal to numpy's, KL within the bound."""
    w = out["weights"]
    assert not bool(out["skipped"]), "finite inputs and no KL violation: must not be skipped"
    assert w.shape == (n,) and w.dtype == torch.float64
    assert torch.isfinite(w).all() and (w >= 0).all()
    assert w.max().item() == 1.0
    wn = w.numpy()
    assert out["kl"].item() == pytest.approx(kl_numpy(wn), rel=1e-9, abs=1e-12)
    ess = wn.sum() ** 2 / (wn**2).sum()
    assert out["ess"].item() == pytest.approx(ess, rel=1e-9) and 1.0 - 1e-9 <= ess <= n + 1e-9
    if epsilon is not None:
        assert kl_numpy(wn) <= epsilon * (1 + KL_RTOL)
        for key in ("eta", "v", "dual"):
            assert torch.isfinite(out[key]).all(), key
        assert out["eta"].item() > 0


# --------------------------------------------------------------------------------------------
# Step-based REPS (forward)
# --------------------------------------------------------------------------------------------
SINGLE_EPISODE_REASON = (
    "one episode, guarded: 40 samples for 34 value parameters, the unregularised dual is "
    "unbounded and the ridge-regularised optimum has its KL bound inactive (eta -> 0, "
    "KL < eps, weights a limit like the constant-return case but without a closed form); "
    "L-BFGS stops at eta ~ eta_min far from it (duality gap 1e0-1e2 std(b), converged=False). "
    "The weights stay finite and within the bound, so the guard does not skip them."
)
UNGUARDED_SMALL_REASON = (
    "unguarded at returns x1e-6: the dual is ~1e-6 in size and curved like 1/eta ~ 1e7 in v, "
    "so L-BFGS steps lower it by less than the absolute tolerance_change (1e-14) long before "
    "the optimum (return_to_go converges with tolerance_change=0; bellman and the episodic "
    "form stay ill-conditioned in those units): converged=False, duality gap 1e-2 to 1e3 "
    "std(b). The guarded default scales the returns (docs/method.md 'Hazards': L-BFGS needs it)."
)


def _gap_marks(case, standardize):
    if case == "single_episode" and standardize:
        return pytest.mark.xfail(strict=True, reason=SINGLE_EPISODE_REASON)
    if case == "x1e-6" and not standardize:
        return pytest.mark.xfail(strict=True, reason=UNGUARDED_SMALL_REASON)
    return ()


def _step_params(with_marks: bool):
    return [
        pytest.param(
            case,
            adv,
            std,
            marks=_gap_marks(case, std) if with_marks else (),
            id=f"{case}-{adv}-{tag}",
        )
        for case in CASES
        for adv in ("return_to_go", "bellman")
        for std, tag in ((True, "guarded"), (False, "unguarded"))
    ]


@pytest.mark.parametrize("case, advantage, standardize", _step_params(with_marks=False))
def test_step_reps_weights_valid(case, advantage, standardize):
    out = step_result(case, advantage, standardize)
    assert_valid_weights(out, stressed(case)["obs"].shape[0], EPSILON)


@pytest.mark.parametrize("case, advantage, standardize", _step_params(with_marks=True))
def test_step_reps_weights_optimal(case, advantage, standardize):
    d = stressed(case)
    out = step_result(case, advantage, standardize)
    gap, g, reported = duality_gap(out, advantage, standardize, EPSILON, d=d)
    # the reported dual is the dual of the reported eta and v
    assert reported == pytest.approx(g, rel=1e-6, abs=1e-8)
    assert -GAP_TOL <= gap <= GAP_TOL, f"duality gap {gap:.3g}"


@pytest.mark.parametrize("advantage", ["return_to_go", "bellman"])
@pytest.mark.parametrize("case", list(SCALES))
def test_step_guarded_weights_invariant_to_return_scale(case, advantage):
    base, out = step_result("x1", advantage, True), step_result(case, advantage, True)
    assert_weights_close(out["weights"], base["weights"], rtol=1e-6)
    # eta is in return units: it scales with them
    assert out["eta"].item() == pytest.approx(SCALES[case] * base["eta"].item(), rel=1e-6)


@pytest.mark.parametrize("advantage", ["return_to_go", "bellman"])
def test_step_unguarded_weights_are_not_scale_invariant(advantage):
    """Without standardisation the ridge acts in raw units: returns x s equal the unit-scale
    problem with ridge x s (eta = s eta', v = s v'), so x1e6 is the heavily regularised one."""
    base = step_result("x1", advantage, False)
    big = step_result("x1e6", advantage, False)
    equivalent = step_result("x1", advantage, False, ridge=RIDGE * 1e6)
    assert_weights_close(big["weights"], equivalent["weights"], rtol=1e-5)
    assert big["eta"].item() == pytest.approx(1e6 * equivalent["eta"].item(), rel=1e-5)
    diff = np.abs(normalised(big["weights"]) - normalised(base["weights"])).max()
    assert diff > 0.05 * normalised(base["weights"]).max()


@pytest.mark.parametrize("standardize", [True, False], ids=["guarded", "unguarded"])
@pytest.mark.parametrize("advantage", ["return_to_go", "bellman"])
def test_step_duplicated_samples_repeat_the_weights(advantage, standardize):
    base = step_result("x1", advantage, standardize)
    dup = step_result("duplicated", advantage, standardize)
    assert_weights_close(dup["weights"], base["weights"].repeat(2), rtol=1e-6)
    assert dup["eta"].item() == pytest.approx(base["eta"].item(), rel=1e-6)
    assert dup["kl"].item() == pytest.approx(base["kl"].item(), rel=1e-6)


@pytest.mark.parametrize("precondition", [True, False])
def test_step_rank_deficient_features_without_ridge_only_the_span_matters(precondition):
    """Without a ridge the weights depend only on the span of [1, features]: copies, linear
    combinations and zero columns give the weights of the 12 independent columns alone
    (return_to_go: this batch's unregularised dual is bounded; bellman's, with terminal steps,
    is not). Found: the preconditioner amplified the singular directions 1e5-fold and the
    solver stopped with 20% weight errors."""
    d = stressed("rank_deficient")
    reduced = dict(d, obs=d["obs"][:, :12], next_obs=d["next_obs"][:, :12])
    reps = REPS(epsilon=EPSILON, ridge=0.0, solver=dict(precondition=precondition))
    full, small = reps(dual_input(d)), reps(dual_input(reduced))
    for out in (full, small):
        assert_valid_weights(out, d["obs"].shape[0], EPSILON)
        assert out["converged"]
    assert_weights_close(full["weights"], small["weights"], rtol=1e-5)
    assert full["eta"].item() == pytest.approx(small["eta"].item(), rel=1e-6)


@pytest.mark.parametrize("standardize", [True, False], ids=["guarded", "unguarded"])
@pytest.mark.parametrize("advantage", ["return_to_go", "bellman"])
def test_step_zero_feature_columns_change_nothing(advantage, standardize):
    """All-zero columns: dropped when standardising (coefficient 0), inert otherwise."""
    d = stressed("rank_deficient")
    without = dict(d, obs=d["obs"][:, :24], next_obs=d["next_obs"][:, :24])
    full = step_result("rank_deficient", advantage, standardize)
    small = REPS(epsilon=EPSILON, advantage=advantage, standardize=standardize)(dual_input(without))
    assert_weights_close(full["weights"], small["weights"], rtol=1e-6)
    zero_coefficients = full["v"][1 + 24 : 1 + 30].abs().max().item()
    if standardize:  # dropped: reported as exactly 0
        assert zero_coefficients == 0.0
    else:  # no gradient along them; only the preconditioner's rounding
        assert zero_coefficients <= 1e-12 * full["v"].abs().max().item()


def test_step_constant_returns_give_the_information_projection():
    """Constant returns: nothing to prefer, the dual's infimum is at eta -> 0 and the weights
    are the distribution closest to uniform that satisfies the dual's matching constraint
    sum_i p_i psi_i = mean_j psi'_j (return_to_go). Near-uniform, not uniform: the batch's
    next states are not distributed like its states (episodes drift towards the goal)."""
    d = stressed("constant")
    for standardize in (True, False):
        out = step_result("constant", "return_to_go", standardize)
        _, A, c, _ = dual_terms("return_to_go", True, d)
        expected, kl = information_projection(A, c)
        assert_weights_close(out["weights"], expected, rtol=1e-5)
        assert out["kl"].item() == pytest.approx(kl, rel=1e-4)
        assert 1e-3 < kl < 0.05 * EPSILON  # near-uniform, bound inactive
        assert out["converged"]


@pytest.mark.parametrize("advantage", ["return_to_go", "bellman"])
def test_step_constant_returns_on_a_stationary_batch_give_uniform_weights(advantage):
    """When uniform weights meet the matching constraint (psi' a permutation of psi, no
    terminal step) constant returns give exactly uniform weights."""
    d = dict(stressed("constant"))
    n = d["obs"].shape[0]
    order = torch.randperm(n, generator=torch.Generator().manual_seed(3))
    d["terminated"] = torch.zeros(n, dtype=torch.bool)
    td = dual_input(d)
    td["next", "psi"] = td["psi"][order]  # time features included
    for standardize in (True, False):
        out = REPS(epsilon=EPSILON, advantage=advantage, standardize=standardize)(td)
        assert_valid_weights(out, n, EPSILON)
        np.testing.assert_allclose(out["weights"].numpy(), 1.0, atol=1e-6)


@pytest.mark.parametrize("standardize", [True, False], ids=["guarded", "unguarded"])
def test_step_constant_bellman_rewards_are_not_near_uniform(standardize):
    """bellman: no distribution meets its matching constraints on this batch (the information
    projection has no minimiser: some v has A v < 0 on every sample, as with terminal steps,
    where V(x') = 0), so even constant rewards give the ridge-regularised optimum, which uses
    the whole KL budget (the duality-gap test checks that it is the optimum)."""
    d = stressed("constant")
    _, A, _, _ = dual_terms("bellman", True, d)
    lp = linprog(np.zeros(A.shape[1]), A_ub=A, b_ub=-np.ones(len(A)), bounds=(None, None))
    assert lp.status == 0  # A v <= -1 feasible: the constraints cannot be met
    out = step_result("constant", "bellman", standardize)
    assert out["kl"].item() == pytest.approx(EPSILON, rel=KL_RTOL)


# --------------------------------------------------------------------------------------------
# Episodic REPS (solve)
# --------------------------------------------------------------------------------------------
def _episodic_params(with_marks: bool):
    # a single episode is one sample here: weights [1], nothing to optimise
    return [
        pytest.param(
            case,
            std,
            marks=_gap_marks(case, std) if with_marks and case != "single_episode" else (),
            id=f"{case}-{tag}",
        )
        for case in CASES
        for std, tag in ((True, "guarded"), (False, "unguarded"))
    ]


@pytest.mark.parametrize("case, standardize", _episodic_params(with_marks=False))
def test_episodic_reps_weights_valid(case, standardize):
    ctx = stressed_contexts(case)
    out = episodic_result(case, standardize)
    assert_valid_weights(out, ctx[0].shape[0], EPSILON_EPISODIC)
    if case in ("constant", "single_episode"):  # uniform meets the constraint: uniform
        np.testing.assert_allclose(out["weights"].numpy(), 1.0, atol=1e-6)
    else:
        assert out["kl"].item() == pytest.approx(EPSILON_EPISODIC, rel=KL_RTOL)


@pytest.mark.parametrize("case, standardize", _episodic_params(with_marks=True))
def test_episodic_reps_weights_optimal(case, standardize):
    ctx = stressed_contexts(case)
    out = episodic_result(case, standardize)
    gap, g, reported = duality_gap(out, "episodic", standardize, EPSILON_EPISODIC, ctx=ctx)
    assert reported == pytest.approx(g, rel=1e-6, abs=1e-8)
    assert -GAP_TOL <= gap <= GAP_TOL, f"duality gap {gap:.3g}"


@pytest.mark.parametrize("case", ["x1e-6", "x1e6", "duplicated"])
def test_episodic_guarded_invariances(case):
    base, out = episodic_result("x1", True), episodic_result(case, True)
    expected = base["weights"].repeat(2) if case == "duplicated" else base["weights"]
    assert_weights_close(out["weights"], expected, rtol=1e-6)
    scale = SCALES.get(case, 1.0)
    assert out["eta"].item() == pytest.approx(scale * base["eta"].item(), rel=1e-6)


# --------------------------------------------------------------------------------------------
# RWR (no KL bound: its KL is only checked against numpy)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", CASES)
def test_rwr_weights(case):
    d = stressed(case)
    out = rwr_result(case)
    assert_valid_weights(out, d["obs"].shape[0], None)
    q = d["return_to_go"].numpy()
    spread = q.max() - q.min()
    expected = np.ones_like(q) if spread == 0 else np.exp(10.0 * (q - q.max()) / spread)
    np.testing.assert_allclose(out["weights"].numpy(), expected, rtol=1e-9, atol=1e-300)
    if case in SCALES:  # exactly scale invariant
        base = rwr_result("x1")["weights"].numpy()
        np.testing.assert_allclose(out["weights"].numpy(), base, rtol=1e-9, atol=1e-300)
    if case == "duplicated":
        base = rwr_result("x1")["weights"].repeat(2).numpy()
        np.testing.assert_allclose(out["weights"].numpy(), base, rtol=1e-12)


# --------------------------------------------------------------------------------------------
# Reducers fitted with the stressed weights
# --------------------------------------------------------------------------------------------
REDUCERS = {
    "none": dict(),
    "pca": dict(),
    "rwpca_rows": dict(weighting="rows"),
    "rwpca_cov": dict(weighting="cov"),
    "rwpca_monotone": dict(dims_rule="monotone"),  # fitted on the x1 batch first
    "kpca": dict(landmarks=LANDMARKS),
    "pre_pca": dict(),
    "cmi": dict(),
}
SOURCES = ["reps_return_to_go", "reps_bellman", "reps_unguarded", "rwr", "reps_episodic"]


def reducer_batch(case: str, source: str):
    """(features, weights, returns, new features of another batch) for ``source``'s weights."""
    if source == "reps_episodic":
        j, s = stressed_contexts(case)
        features, returns = s.float(), j
        weights = episodic_result(case, True)["weights"]
        new = contexts(seed=1)[1].float()
        if case == "rank_deficient":
            new = rank_deficient(new)
    else:
        d = stressed(case)
        features, returns = d["obs"], d["return_to_go"]
        if source == "rwr":
            weights = rwr_result(case)["weights"]
        elif source == "reps_unguarded":
            weights = step_result(case, "return_to_go", False)["weights"]
        else:
            weights = step_result(case, source.removeprefix("reps_"), True)["weights"]
        new = rollouts(1)["obs"]
        if case == "rank_deficient":
            new = rank_deficient(new)
    return features, weights, returns, new


def fitted_reducers(case: str, source: str):
    """(features, new features, {label: reducer fitted with the case's weights})."""
    features, weights, returns, new = reducer_batch(case, source)
    reducers = {}
    for label, options in REDUCERS.items():
        name = label.split("_")[0] if label.startswith("rwpca") else label
        reducer = make_reducer(name, features.shape[1], **options)
        if label == "rwpca_monotone":
            x1_features, x1_weights, _, _ = reducer_batch("x1", source)
            reducer.fit(x1_features, x1_weights)
            reducer.previous_n = reducer.n_components
        reducers[label] = reducer.fit(features, weights, returns=returns)
    return features, new, reducers


@pytest.mark.parametrize("source", SOURCES)
@pytest.mark.parametrize("case", CASES)
def test_reducers_valid_with_stressed_weights(case, source):
    features, new, reducers = fitted_reducers(case, source)
    n_samples, m = features.shape
    rank = int(np.linalg.matrix_rank(features.double().numpy()))
    for label, reducer in reducers.items():
        n = reducer.n_components
        assert reducer.n_features == m, label
        if label == "kpca":
            assert 1 <= n <= min(LANDMARKS, n_samples), label
        else:
            assert 1 <= n <= m, label
        for name, buffer in reducer.named_buffers():
            if buffer.is_floating_point():
                assert torch.isfinite(buffer).all(), (label, name)
        if label not in ("none", "cmi"):
            t = reducer.components.double()
            torch.testing.assert_close(
                t.T @ t, torch.eye(n, dtype=torch.float64), atol=1e-5, rtol=0
            )
            assert bool(reducer.fitted), label
        if label in ("pca", "rwpca_rows", "rwpca_cov", "pre_pca"):
            assert n <= max(rank, 1), (label, n, rank)  # zero eigenvalues never count
        if label == "rwpca_monotone":  # never below the previous fit's n, even past the rank
            assert n >= reducer.previous_n, (n, reducer.previous_n)
        if label == "cmi":
            selected = reducer.selected
            assert len(set(selected.tolist())) == n and 0 <= selected.min() <= selected.max() < m
        out = reducer(new)
        assert out.shape == (new.shape[0], n) and out.dtype == new.dtype, label
        assert torch.isfinite(out).all(), label
        assert torch.isfinite(reducer(features)).all(), label


@pytest.mark.parametrize("source", ["reps_return_to_go", "rwr", "reps_episodic"])
def test_pca_family_unchanged_by_duplicating_every_sample(source):
    """Duplicated samples (with their duplicated weights) leave the subspace and n unchanged."""
    _, _, base = fitted_reducers("x1", source)
    _, _, dup = fitted_reducers("duplicated", source)
    for label in ("pca", "rwpca_rows", "rwpca_cov"):
        t0, t1 = base[label].components.double(), dup[label].components.double()
        assert t0.shape == t1.shape, label
        torch.testing.assert_close(
            (t0.T @ t1).abs(), torch.eye(t0.shape[1]).double(), atol=1e-4, rtol=0
        )
