"""Tests of rwdr.objectives: REPS dual (paper Eqs. 4-6), its solver, and RWR weights.

The oracles are independent: finite differences, a numpy/scipy re-implementation of the
standardised dual, naive per-sample loops, linear programming, and exact invariances.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from scipy.optimize import linprog, minimize
from scipy.special import logsumexp
from tensordict import TensorDict

import rwdr.objectives as obj
from rwdr.objectives import (
    REPS,
    RWR,
    bellman_error,
    bellman_error_terms,
    effective_sample_size,
    episodic_advantage,
    episodic_advantage_terms,
    make_algorithm,
    reps_dual,
    reps_weights,
    return_to_go_advantage,
    return_to_go_advantage_terms,
    rwr_weights,
    sample_kl,
)
from rwdr.objectives.dual_solver import _preconditioner

KL_RTOL = 1e-3


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------
def episodes_batch(
    seed: int,
    n_episodes: int = 20,
    length: tuple[int, int] = (5, 15),
    p: int = 4,
    terminal: bool = True,
) -> TensorDict:
    """A flat batch of steps from random linear-dynamics episodes with returns-to-go."""
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(p, generator=g)
    psis, nexts, rewards, terms, rtg = [], [], [], [], []
    for _ in range(n_episodes):
        T = int(torch.randint(length[0], length[1] + 1, (1,), generator=g))
        x = torch.randn(T + 1, p, generator=g).cumsum(0) * 0.3
        r = x[1:] @ w + 0.5 * torch.randn(T, generator=g)
        psis.append(x[:-1])
        nexts.append(x[1:])
        rewards.append(r)
        t = torch.zeros(T, dtype=torch.bool)
        t[-1] = terminal
        terms.append(t)
        rtg.append(r.flip(0).cumsum(0).flip(0))
    n = sum(len(r) for r in rewards)
    return TensorDict(
        {
            "psi": torch.cat(psis),
            "next": {
                "psi": torch.cat(nexts),
                "reward": torch.cat(rewards)[:, None],
                "terminated": torch.cat(terms)[:, None],
            },
            "return_to_go": torch.cat(rtg)[:, None],
        },
        batch_size=[n],
    )


def contexts(seed: int, n: int = 150, m: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, m, generator=g)
    j = s @ torch.randn(m, generator=g) + torch.randn(n, generator=g) ** 3
    return j, s


def kl_numpy(w: np.ndarray) -> float:
    p = w / w.sum()
    p = p[p > 1e-10]
    return float(np.sum(p * np.log(len(w) * p)))


def normalised(w: torch.Tensor) -> np.ndarray:
    w = w.double().numpy()
    return w / w.sum()


def assert_weights_close(w1: torch.Tensor, w2, rtol: float) -> None:
    p1, p2 = normalised(w1), np.asarray(w2) / np.sum(w2)
    np.testing.assert_allclose(p1, p2, rtol=0, atol=rtol * p2.max())


# --------------------------------------------------------------------------------------------
# Advantages against naive per-sample loops
# --------------------------------------------------------------------------------------------
def test_advantages_match_naive_loops():
    td = episodes_batch(0, n_episodes=4)
    psi, nx = td["psi"].double(), td["next", "psi"].double()
    r, term = td["next", "reward"].double()[:, 0], td["next", "terminated"][:, 0]
    q = td["return_to_go"].double()[:, 0]
    v = torch.randn(psi.shape[1] + 1, dtype=torch.float64)

    def V(x):
        return v[0] + x @ v[1:]

    n = len(r)
    naive_bellman = [r[i] + (0.0 if term[i] else V(nx[i])) - V(psi[i]) for i in range(n)]
    mean_next = sum(V(nx[j]) for j in range(n)) / n
    naive_rtg = [q[i] - V(psi[i]) + mean_next for i in range(n)]
    torch.testing.assert_close(bellman_error(v, psi, nx, r, term), torch.stack(naive_bellman))
    torch.testing.assert_close(return_to_go_advantage(v, psi, nx, q), torch.stack(naive_rtg))

    j, s = contexts(0, n=20, m=psi.shape[1])
    naive_episodic = torch.stack([j[i].double() - V(s[i].double()) for i in range(20)])
    torch.testing.assert_close(episodic_advantage(v, j, s), naive_episodic)
    # The terms of the affine form agree with the functions.
    adv = bellman_error_terms(psi, nx, r, term)
    torch.testing.assert_close(adv.b + adv.A @ v, bellman_error(v, psi, nx, r, term))


# --------------------------------------------------------------------------------------------
# Dual: gradient against central finite differences
# --------------------------------------------------------------------------------------------
def _forms():
    td = episodes_batch(1, n_episodes=6)
    psi, nx = td["psi"], td["next", "psi"]
    j, s = contexts(1, n=60)
    return {
        "return_to_go": return_to_go_advantage_terms(psi, nx, td["return_to_go"]),
        "bellman": bellman_error_terms(psi, nx, td["next", "reward"], td["next", "terminated"]),
        "episodic": episodic_advantage_terms(j, s),
    }


@pytest.mark.parametrize("form", ["return_to_go", "bellman", "episodic"])
def test_dual_gradient_matches_central_finite_differences(form):
    adv = _forms()[form]
    gen = torch.Generator().manual_seed(3)
    eps, ridge, ridge0 = 0.7, 0.05, 0.02
    for eta0 in (0.3, 2.0, 15.0):
        theta = torch.cat(
            [torch.tensor([eta0]), 0.3 * torch.randn(adv.num_params, generator=gen)]
        ).double()

        def f(t):
            return reps_dual(t[0], t[1:], adv, eps, ridge=ridge, ridge_constant=ridge0)

        t = theta.clone().requires_grad_(True)
        f(t).backward()
        h = 1e-6
        fd = torch.zeros_like(theta)
        for k in range(len(theta)):
            e = torch.zeros_like(theta)
            e[k] = h
            fd[k] = (f(theta + e) - f(theta - e)) / (2 * h)
        torch.testing.assert_close(t.grad, fd, rtol=1e-6, atol=1e-7)


def test_dual_value_against_direct_formula():
    adv = _forms()["episodic"]
    eta, v = torch.tensor(0.8, dtype=torch.float64), torch.randn(adv.num_params).double()
    delta = (adv.b + adv.A @ v).numpy()
    direct = 0.8 * 0.3 + adv.c.numpy() @ v.numpy() + 0.8 * np.log(np.mean(np.exp(delta / 0.8)))
    direct += 0.1 * float((v[1:] ** 2).sum())
    assert reps_dual(eta, v, adv, 0.3, ridge=0.1).item() == pytest.approx(direct, rel=1e-12)
    # log-sum-exp: huge advantages stay finite.
    big = obj.AffineAdvantage(adv.b * 1e6, adv.A, adv.c)
    assert torch.isfinite(reps_dual(eta, v, big, 0.3))


# --------------------------------------------------------------------------------------------
# At the optimum the sample KL equals epsilon
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("epsilon", [0.1, 0.5, 1.0, 2.0])
def test_kl_equals_epsilon_at_optimum(epsilon):
    td = episodes_batch(2)
    j, s = contexts(2)
    outs = {
        "return_to_go": REPS(epsilon=epsilon)(td),
        "bellman": REPS(epsilon=epsilon, advantage="bellman")(td),
        "episodic": REPS(epsilon=epsilon).solve(j, s),
        "episodic_no_context": REPS(epsilon=epsilon).solve(j),
    }
    for name, out in outs.items():
        assert not out["skipped"], name
        assert out["kl"].item() == pytest.approx(epsilon, rel=KL_RTOL), name
        # independent KL of the returned weights
        assert kl_numpy(out["weights"].numpy()) == pytest.approx(epsilon, rel=KL_RTOL), name
        assert out["converged"], name


# --------------------------------------------------------------------------------------------
# Same optimum as scipy on an independent numpy implementation of the same dual
# --------------------------------------------------------------------------------------------
def _standardise_np(*arrays):
    x = np.concatenate(arrays, axis=0)
    mu, sd = x.mean(0), x.std(0)
    return [(a - mu) / sd for a in arrays], mu, sd


def _scipy_solve(b, A, c, eps, ridge_vec):
    n = len(b)
    b_mean, s = b.mean(), b.std()
    bs = (b - b_mean) / s

    def f(th):
        eta, v = math.exp(th[0]), th[1:]
        z = (bs + A @ v) / eta
        lse = logsumexp(z)
        p = np.exp(z - lse)
        lme = lse - math.log(n)
        g = eta * eps + c @ v + eta * lme + np.sum(ridge_vec * v**2)
        grad = np.concatenate([[eta * (eps + lme - p @ z)], c + A.T @ p + 2 * ridge_vec * v])
        return g, grad

    res = minimize(
        f,
        np.zeros(A.shape[1] + 1),
        jac=True,
        method="L-BFGS-B",
        options=dict(maxiter=20000, maxfun=40000, ftol=1e-16, gtol=1e-11, maxcor=50),
    )
    eta_s, v_s = math.exp(res.x[0]), res.x[1:]
    delta = bs + A @ v_s
    w = np.exp((delta - delta.max()) / eta_s)
    return s * eta_s, s * v_s, w


SOLVER_ROUNDS = {
    "default": {},
    # 3-iteration rounds: many restarts, each re-whitened at the current weights (or not)
    "short_rounds_recondition": dict(max_iter=3, max_restarts=200, recondition=True),
    "short_rounds_fixed": dict(max_iter=3, max_restarts=200, recondition=False),
}


@pytest.mark.parametrize("form", ["return_to_go", "bellman", "episodic"])
@pytest.mark.parametrize("epsilon", [0.3, 1.0])
@pytest.mark.parametrize(
    "precondition, rounds",
    [(True, "default"), (False, "default")]
    + [(True, name) for name in SOLVER_ROUNDS if name != "default"],  # recondition needs P
)
def test_same_optimum_as_scipy(form, epsilon, precondition, rounds):
    ridge = 1e-3
    options = dict(ridge=ridge, solver=dict(precondition=precondition, **SOLVER_ROUNDS[rounds]))
    if form == "episodic":
        j, s = contexts(4, n=200, m=4)
        (z,), mu, sd = _standardise_np(s.double().numpy())
        psi = np.hstack([np.ones((len(z), 1)), z])
        b, A, c = j.double().numpy(), -psi, psi.mean(0)
        ridge_vec = np.r_[0.0, np.full(z.shape[1], ridge)]  # constant cancels: no ridge needed
        out = REPS(epsilon=epsilon, **options).solve(j, s)
    else:
        td = episodes_batch(4, n_episodes=25, p=5)
        (z, zn), mu, sd = _standardise_np(
            td["psi"].double().numpy(), td["next", "psi"].double().numpy()
        )
        one = np.ones((len(z), 1))
        psi, psin = np.hstack([one, z]), np.hstack([one, zn])
        c = np.zeros(psi.shape[1])
        if form == "return_to_go":
            b, A = td["return_to_go"].double().numpy()[:, 0], psin.mean(0) - psi
            ridge_vec = np.r_[0.0, np.full(z.shape[1], ridge)]  # constant column is 0
        else:
            alive = 1.0 - td["next", "terminated"].double().numpy()
            b, A = td["next", "reward"].double().numpy()[:, 0], alive * psin - psi
            ridge_vec = np.full(psi.shape[1], ridge)  # ridge_constant defaults to ridge
        out = REPS(epsilon=epsilon, advantage=form, **options)(td)
    eta_sp, v_sp, w_sp = _scipy_solve(b, A, c, epsilon, ridge_vec)
    assert not out["skipped"]
    if rounds != "default":
        assert out["num_iter"] > 3  # it did restart
    assert out["eta"].item() == pytest.approx(eta_sp, rel=1e-4)
    assert_weights_close(out["weights"], w_sp, rtol=1e-4)
    # v in the original feature units: v_k = v_z,k / sd_k
    v_raw_sp = v_sp[1:] / sd
    np.testing.assert_allclose(
        out["v"][1:].numpy(), v_raw_sp, rtol=0, atol=1e-3 * np.abs(v_raw_sp).max()
    )


# --------------------------------------------------------------------------------------------
# The module interface
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("advantage", ["return_to_go", "bellman"])
def test_forward_leaves_input_unchanged_and_outputs_are_detached(advantage, dtype):
    # float64 inputs are used without a copy inside: nothing may write into them
    td = episodes_batch(5).apply(lambda x: x.to(dtype) if x.is_floating_point() else x)
    td["psi"].requires_grad_(False)
    before = td.clone(recurse=True)
    keys_before = sorted(td.keys(include_nested=True, leaves_only=True), key=str)
    out = REPS(epsilon=0.5, advantage=advantage)(td)
    assert sorted(td.keys(include_nested=True, leaves_only=True), key=str) == keys_before
    for key in keys_before:
        assert td[key].dtype == before[key].dtype
        assert torch.equal(td[key], before[key]), key
    assert out.batch_size == torch.Size([])
    assert out["weights"].shape == (td.shape[0],)
    assert {"weights", "eta", "kl", "dual", "ess", "skipped", "v"} <= set(out.keys())
    assert not any(str(k).startswith("loss") for k in out.keys())
    assert not any(t.requires_grad for t in out.values())
    assert out["v"].shape == (td["psi"].shape[1] + 1,)
    assert out["ess"].item() == pytest.approx(
        out["weights"].sum().item() ** 2 / (out["weights"] ** 2).sum().item()
    )


def test_forward_does_not_touch_input_that_requires_grad():
    td = episodes_batch(6)
    td["psi"] = td["psi"].clone().requires_grad_(True)
    before = td["psi"].detach().clone()
    out = REPS()(td)
    assert td["psi"].requires_grad and td["psi"].grad is None
    assert torch.equal(td["psi"].detach(), before)
    assert not out["weights"].requires_grad


def test_works_under_no_grad_and_inference_mode():
    td = episodes_batch(15)
    j, s = contexts(15)
    ref, ref_ep = REPS()(td), REPS().solve(j, s)
    for context in (torch.no_grad, torch.inference_mode):
        with context():
            out, out_ep = REPS()(td), REPS().solve(j, s)
        torch.testing.assert_close(out["weights"], ref["weights"])
        torch.testing.assert_close(out_ep["weights"], ref_ep["weights"])
    with torch.inference_mode():
        td_inference = episodes_batch(15)  # inference tensors as input
        out = REPS()(td_inference)
    torch.testing.assert_close(out["weights"], ref["weights"])


def test_set_keys_and_validation():
    td = episodes_batch(7)
    renamed = TensorDict(
        {"obs_feat": td["psi"], "next": {"obs_feat": td["next", "psi"]}, "G": td["return_to_go"]},
        batch_size=td.batch_size,
    )
    loss = REPS()
    loss.set_keys(psi="obs_feat", return_to_go="G")
    assert loss.in_keys == ["obs_feat", ("next", "obs_feat"), "G"]
    torch.testing.assert_close(loss(renamed)["weights"], REPS()(td)["weights"])
    with pytest.raises(ValueError):
        loss.set_keys(foo="bar")
    with pytest.raises(ValueError, match="epsilon must be a positive finite number, got 0.0"):
        REPS(epsilon=0.0)
    with pytest.raises(ValueError, match="epsilon must be a positive finite number, got -1.0"):
        REPS(epsilon=-1.0)
    refused = "advantage must be one of return_to_go, bellman, got 'gae'"
    with pytest.raises(ValueError, match=refused):
        REPS(advantage="gae")
    assert isinstance(make_algorithm("reps", epsilon=0.9), REPS)
    assert make_algorithm("reps", epsilon=0.9).epsilon == 0.9
    assert isinstance(make_algorithm("rwr", beta=5.0), RWR)
    with pytest.raises(ValueError, match=r"\['reps', 'rwr'\]"):
        make_algorithm("ppo")


# --------------------------------------------------------------------------------------------
# Invariances: return shift and scale (the scaling inside the dual)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("advantage", ["return_to_go", "bellman"])
def test_step_weights_invariant_to_return_shift_and_scale(advantage):
    td = episodes_batch(8)
    base = REPS(epsilon=1.0, advantage=advantage)(td)
    key = "return_to_go" if advantage == "return_to_go" else ("next", "reward")
    for scale, shift in [(1.0, 1e3), (1e-6, 0.0), (1e6, 0.0), (1e6, -1e8)]:
        other = td.clone()
        other[key] = td[key].double() * scale + shift
        out = REPS(epsilon=1.0, advantage=advantage)(other)
        assert not out["skipped"]
        assert torch.isfinite(out["weights"]).all()
        assert_weights_close(out["weights"], base["weights"].numpy(), rtol=1e-6)
        # eta is in return units: it scales with the returns and ignores the shift
        assert out["eta"].item() == pytest.approx(scale * base["eta"].item(), rel=1e-6)


def test_episodic_weights_invariant_to_return_shift_and_scale():
    j, s = contexts(9)
    base = REPS(epsilon=0.8).solve(j, s)
    for scale, shift in [(1.0, -5e3), (1e-6, 0.0), (1e6, 0.0)]:
        out = REPS(epsilon=0.8).solve(j.double() * scale + shift, s)
        assert torch.isfinite(out["weights"]).all() and not out["skipped"]
        assert_weights_close(out["weights"], base["weights"].numpy(), rtol=1e-6)
        assert out["eta"].item() == pytest.approx(scale * base["eta"].item(), rel=1e-6)
        # dual in the original units: g(s J + m) = s g(J) + m (ridge term in scaled units)
        assert out["dual"].item() == pytest.approx(
            scale * base["dual"].item() + shift, rel=1e-6, abs=1e-6 * scale
        )


def test_feature_affine_rescaling_does_not_change_weights():
    """Standardisation makes the weights independent of the features' units and offsets."""
    td = episodes_batch(10)
    base = REPS(epsilon=1.0)(td)
    other = td.clone()
    a = torch.tensor([1e-4, 1.0, 1e4, -3.0])
    other["psi"] = td["psi"].double() * a + 100.0
    other["next", "psi"] = td["next", "psi"].double() * a + 100.0
    out = REPS(epsilon=1.0)(other)
    assert_weights_close(out["weights"], base["weights"].numpy(), rtol=1e-5)
    # v is reported in the original units: same value function differences
    x = td["psi"].double()
    v0, v1 = base["v"], out["v"]
    torch.testing.assert_close(
        (x @ v0[1:]) - (x[0] @ v0[1:]),
        ((x * a + 100) @ v1[1:]) - ((x[0] * a + 100) @ v1[1:]),
        rtol=1e-4,
        atol=1e-4 * float((x @ v0[1:]).abs().max()),
    )


# --------------------------------------------------------------------------------------------
# docs/method.md "Hazards": short episodes, many features -> dual unbounded below in v
# --------------------------------------------------------------------------------------------
def short_episodes(seed: int, n_episodes: int = 30, p: int = 200) -> TensorDict:
    """2-3 step episodes whose features drift far (final - initial) relative to their spread."""
    g = torch.Generator().manual_seed(seed)
    direction = torch.randn(p, generator=g)
    psis, nexts, rtg = [], [], []
    for _ in range(n_episodes):
        T = int(torch.randint(2, 4, (1,), generator=g))
        base = 100.0 + 1e-2 * torch.randn(p, generator=g)
        x = torch.stack(
            [base + 5.0 * t * direction + 1e-2 * torch.randn(p, generator=g) for t in range(T + 1)]
        )
        r = torch.randn(T, generator=g)
        psis.append(x[:-1])
        nexts.append(x[1:])
        rtg.append(r.flip(0).cumsum(0).flip(0))
    n = sum(len(q) for q in rtg)
    return TensorDict(
        {"psi": torch.cat(psis), "next": {"psi": torch.cat(nexts)}, "return_to_go": torch.cat(rtg)},
        batch_size=[n],
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_stress_short_episodes_unguarded_diverges_guarded_stays_finite(seed):
    eps = 1.0
    td = short_episodes(seed)
    # Oracle: the unregularised dual is unbounded below iff some v has A v < 0 on every
    # sample (then g(eta, t v) -> -inf as t -> inf). Check feasibility of A v <= -1 by LP.
    adv = return_to_go_advantage_terms(td["psi"], td["next", "psi"], td["return_to_go"])
    lp = linprog(
        np.zeros(adv.num_params),
        A_ub=adv.A.numpy(),
        b_ub=-np.ones(adv.num_samples),
        bounds=[(None, None)] * adv.num_params,
        method="highs",
    )
    assert lp.status == 0, "construction should make the dual unbounded below"

    unguarded = REPS(epsilon=eps, standardize=False, ridge=0.0)(td)
    diverged = (
        bool(unguarded["skipped"])
        or not torch.isfinite(unguarded["v"]).all()
        or unguarded["v"].abs().max() > 1e8
        or unguarded["eta"] > 1e8
    )
    assert diverged
    # standardisation alone does not bound it: the ridge does
    no_ridge = REPS(epsilon=eps, ridge=0.0)(td)
    assert bool(no_ridge["skipped"]) or not torch.isfinite(no_ridge["v"]).all()

    guarded = REPS(epsilon=eps)(td)
    assert not guarded["skipped"]
    for key in ("weights", "eta", "v", "dual", "kl", "ess"):
        assert torch.isfinite(guarded[key]).all(), key
    assert guarded["kl"] <= eps * (1 + KL_RTOL)
    assert guarded["kl"].item() == pytest.approx(eps, rel=KL_RTOL)


def test_guard_flags_non_finite_inputs():
    td = episodes_batch(11)
    td["return_to_go"][3] = float("nan")
    out = REPS()(td)
    assert out["skipped"] and not out["converged"]
    assert torch.isnan(out["weights"]).all()
    j, s = contexts(11)
    j[0] = float("inf")
    assert REPS().solve(j, s)["skipped"]
    assert RWR().solve(j)["skipped"]


# --------------------------------------------------------------------------------------------
# Degenerate batches
# --------------------------------------------------------------------------------------------
def _step_batch(psi, nxt, q):
    n = len(q)
    return TensorDict(
        {
            "psi": psi,
            "next": {
                "psi": nxt,
                "reward": q[:, None],
                "terminated": (torch.arange(n) % 7 == 6)[:, None],
            },
            "return_to_go": q[:, None],
        },
        batch_size=[n],
    )


def _degenerate_cases():
    g = torch.Generator().manual_seed(12)
    n, p = 40, 4
    psi, nxt = torch.randn(n, p, generator=g), torch.randn(n, p, generator=g)
    q = torch.randn(n, generator=g)
    return {
        "constant_returns": _step_batch(psi, nxt, torch.full((n,), 3.0)),
        "single_sample": _step_batch(psi[:1], nxt[:1], q[:1]),
        "all_duplicates": _step_batch(psi[:1].repeat(n, 1), nxt[:1].repeat(n, 1), q[:1].repeat(n)),
        "duplicated_groups": _step_batch(
            psi[:10].repeat(4, 1), nxt[:10].repeat(4, 1), q[:10].repeat(4)
        ),
        "rank_deficient": _step_batch(
            torch.cat([psi, psi, 2 * psi[:, :1], torch.ones(n, 1)], 1),
            torch.cat([nxt, nxt, 2 * nxt[:, :1], torch.ones(n, 1)], 1),
            q,
        ),
        "zero_features": _step_batch(torch.zeros(n, 3), torch.zeros(n, 3), q),
    }


@pytest.mark.parametrize("case", list(_degenerate_cases()))
@pytest.mark.parametrize("epsilon", [0.1, 1.0])
def test_degenerate_step_batches(case, epsilon):
    td = _degenerate_cases()[case]
    for advantage in ("return_to_go", "bellman"):
        out = REPS(epsilon=epsilon, advantage=advantage)(td)
        assert not out["skipped"], (case, advantage)
        assert torch.isfinite(out["weights"]).all(), (case, advantage)
        assert out["kl"] <= epsilon * (1 + KL_RTOL), (case, advantage, out["kl"])


@pytest.mark.parametrize("epsilon", [0.1, 1.0, 10.0])
def test_degenerate_episodic(epsilon):
    j, s = contexts(13, n=30)
    cases = {
        "constant": (torch.full((30,), 2.0), s),
        "single": (j[:1], s[:1]),
        "duplicates": (j[:1].repeat(30), s[:1].repeat(30, 1)),
        "rank_deficient": (j, torch.cat([s, s[:, :1] * 3, torch.zeros(30, 1)], 1)),
        "no_context": (j, None),
    }
    for name, (jj, ss) in cases.items():
        out = REPS(epsilon=epsilon).solve(jj, ss)
        assert not out["skipped"], name
        assert torch.isfinite(out["weights"]).all(), name
        assert out["kl"] <= epsilon * (1 + KL_RTOL), name
    # without contexts and with constant returns, nothing can be preferred: uniform weights
    out = REPS(epsilon=epsilon).solve(torch.full((30,), 2.0))
    torch.testing.assert_close(out["weights"], torch.ones(30, dtype=torch.float64))
    # KL bound beyond log N: the hard maximum (all weight on the best sample)
    if epsilon > math.log(30):
        out = REPS(epsilon=epsilon).solve(j)
        assert out["kl"].item() == pytest.approx(math.log(30), rel=1e-6)


# --------------------------------------------------------------------------------------------
# Weights and diagnostics
# --------------------------------------------------------------------------------------------
def test_reps_weights_kl_ess_formulas():
    delta = torch.tensor([0.3, -1.2, 2.0, 2.0, -40.0], dtype=torch.float64)
    eta = 0.7
    expected = np.exp((delta.numpy() - 2.0) / eta)
    np.testing.assert_allclose(reps_weights(delta, eta).numpy(), expected, rtol=1e-14)
    d = np.array([1.0, 0.5, 1e-14, 0.0, 2.0])
    p = d / d.sum()
    kept = p[p > 1e-10]
    assert sample_kl(torch.tensor(d)).item() == pytest.approx(np.sum(kept * np.log(5 * kept)))
    assert sample_kl(torch.ones(7)).item() == pytest.approx(0.0, abs=1e-15)
    assert effective_sample_size(torch.tensor(d)).item() == pytest.approx(
        d.sum() ** 2 / (d**2).sum()
    )


def test_rwr_weights_and_module():
    q = torch.tensor([-3.0, 0.0, 1.5, 7.0, 2.0], dtype=torch.float64)
    expected = np.exp(10.0 * (q.numpy() - 7.0) / 10.0)
    np.testing.assert_allclose(rwr_weights(q).numpy(), expected, rtol=1e-12)
    np.testing.assert_allclose(
        rwr_weights(q, beta=3.0).numpy(), np.exp(3.0 * (q.numpy() - 7.0) / 10.0), rtol=1e-12
    )
    torch.testing.assert_close(rwr_weights(torch.full((4,), 5.0)), torch.ones(4).double())
    out = RWR(beta=10.0).solve(q)
    assert out["eta"].item() == pytest.approx(1.0)
    assert out["kl"].item() == pytest.approx(kl_numpy(expected))
    assert out["ess"].item() == pytest.approx(expected.sum() ** 2 / (expected**2).sum())
    assert not out["skipped"]
    td = episodes_batch(14)
    before = td.clone()
    out = RWR()(td)
    assert (td == before).all()
    np.testing.assert_allclose(
        out["weights"].numpy(), rwr_weights(td["return_to_go"]).numpy(), rtol=1e-12
    )
    assert out["eta"].item() == pytest.approx(
        (td["return_to_go"].max() - td["return_to_go"].min()).item() / 10.0, rel=1e-6
    )
    assert RWR().solve(torch.full((3,), 1.0))["eta"].item() == 0.0


def test_solve_docstring_example():
    returns = torch.randn(100)
    out = REPS(epsilon=1.0).solve(returns)
    assert not out["skipped"] and out["kl"].item() == pytest.approx(1.0, rel=KL_RTOL)
    assert out["weights"].shape == (100,)


# --------------------------------------------------------------------------------------------
# Timing of a pixelworld-sized dual (informational, not run by default)
# --------------------------------------------------------------------------------------------
def _pixelworld_sized(data: str, n: int = 25000, p: int = 441):
    """Random features (i.i.d. uniform), or correlated ones (a smooth 6-d random walk seen
    through 441 tanh "pixels", 25 episodes of 1000 steps) with their returns-to-go."""
    if data == "random":
        g = torch.Generator().manual_seed(0)
        psi, psin = torch.rand(n, p, generator=g), torch.rand(n, p, generator=g)
        return psi, psin, torch.randn(n, generator=g)
    E, T = 25, n // 25
    g = torch.Generator().manual_seed(1)
    lat = (0.05 * torch.randn(E, T + 1, 6, generator=g)).cumsum(1)
    x = torch.tanh(lat @ torch.randn(6, p, generator=g))
    x = x + 0.05 * torch.randn(E, T + 1, p, generator=g)
    r = -(lat[:, 1:, :2] ** 2).sum(-1) + 0.1 * torch.randn(E, T, generator=g)
    q = r.flip(1).cumsum(1).flip(1)
    return x[:, :-1].reshape(-1, p), x[:, 1:].reshape(-1, p), q.reshape(-1)


@pytest.mark.slow
@pytest.mark.parametrize("data", ["random", "random_walk"])
def test_timing_pixelworld_sized_dual_torch_vs_scipy(data, capsys):
    """Timing report (no speed assertion): REPS.forward (standardisation included) with and
    without the preconditioner, against scipy L-BFGS-B on the pre-standardised dual."""
    eps, ridge = 1.0, 1e-3
    psi, psin, q = _pixelworld_sized(data)
    n, p = psi.shape
    td = TensorDict({"psi": psi, "next": {"psi": psin}, "return_to_go": q[:, None]}, batch_size=[n])
    (z, zn), _, _ = _standardise_np(psi.double().numpy(), psin.double().numpy())
    one = np.ones((n, 1))
    A = np.hstack([one, zn]).mean(0) - np.hstack([one, z])
    ridge_vec = np.r_[0.0, np.full(p, ridge)]
    times = {"torch": [], "torch_no_precondition": [], "scipy": []}
    outs = {}
    for _ in range(3):
        for name, pc in (("torch", True), ("torch_no_precondition", False)):
            t0 = time.perf_counter()
            outs[name] = REPS(epsilon=eps, ridge=ridge, solver=dict(precondition=pc))(td)
            times[name].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        eta_sp, _, w_sp = _scipy_solve(q.double().numpy(), A, np.zeros(p + 1), eps, ridge_vec)
        times["scipy"].append(time.perf_counter() - t0)
    with capsys.disabled():
        print(f"\n{n}x{p + 1} dual, {data} features (median of 3, s):")
        for name, ts in times.items():
            extra = f" iters {outs[name]['num_iter'].item()}" if name in outs else ""
            print(f"  {name}: {np.median(ts):.3f} {np.round(ts, 3).tolist()}{extra}")
        print(f"  eta torch {outs['torch']['eta'].item():.10g} scipy {eta_sp:.10g}")
    for out in outs.values():
        assert out["eta"].item() == pytest.approx(eta_sp, rel=1e-4)
        assert_weights_close(out["weights"], w_sp, rtol=1e-4)


# --------------------------------------------------------------------------------------------
# The preconditioner whitens the dual's Hessian in v (autograd Hessian as the oracle)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("weighted", [False, True])
def test_preconditioner_whitens_the_dual_hessian(weighted):
    g = torch.Generator().manual_seed(3)
    n, q, ridge, epsilon = 400, 6, 1e-3, 0.7
    A = (
        torch.randn(n, q, generator=g, dtype=torch.float64)
        @ torch.randn(q, q, generator=g).double()
    )
    # unweighted: the Hessian at uniform weights, i.e. where delta = b + A v is constant
    b = torch.randn(n, generator=g, dtype=torch.float64) if weighted else torch.zeros(n).double()
    problem = obj.AffineAdvantage(b, A, None)
    eta = torch.tensor(0.8, dtype=torch.float64)
    v = (
        torch.randn(q, generator=g, dtype=torch.float64) * 0.3
        if weighted
        else torch.zeros(q).double()
    )
    weights = obj.reps_weights(problem.delta(v), eta) if weighted else None
    P, P_inv = _preconditioner(A, eta, ridge, ridge, weights)
    hessian = torch.autograd.functional.hessian(
        lambda x: obj.reps_dual(eta, x, problem, epsilon, ridge, ridge), v
    )
    torch.testing.assert_close(
        P @ hessian @ P, torch.eye(q, dtype=torch.float64), atol=1e-8, rtol=0
    )
    torch.testing.assert_close(P_inv @ P, torch.eye(q, dtype=torch.float64), atol=1e-10, rtol=0)


@pytest.mark.parametrize("epsilon", [0.05, 1.0, 3.0])
def test_exact_eta_bisection_stops_once_the_interval_cannot_shrink(epsilon):
    """The eta bisection ends when lo and hi are adjacent floats; its result is the full
    100-step bisection's, bit for bit, and its eta's weights have KL = epsilon (scipy's
    brentq on the same KL as oracle)."""
    from scipy.optimize import brentq

    from rwdr.objectives.dual_solver import _exact_log_eta

    generator = torch.Generator().manual_seed(1)
    delta = torch.randn(5000, generator=generator, dtype=torch.float64) * 30
    eta_min, eta_max = 1e-8, 1e8

    def kl(log_eta):
        z = delta / math.exp(log_eta)
        log_p = z - torch.logsumexp(z, 0)
        return float((log_p.exp() * (log_p + math.log(delta.numel()))).sum())

    lo, hi = math.log(eta_min), math.log(eta_max)
    for _ in range(100):  # the loop without the early stop
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if kl(mid) > epsilon else (lo, mid)
    full = math.log(math.exp(0.5 * (lo + hi)) - eta_min)
    found = _exact_log_eta(delta, epsilon, eta_min, eta_max)
    assert found == full
    root = brentq(lambda x: kl(x) - epsilon, math.log(eta_min), math.log(eta_max), xtol=1e-14)
    assert math.log(eta_min + math.exp(found)) == pytest.approx(root, abs=1e-9)
