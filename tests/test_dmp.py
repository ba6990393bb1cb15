"""DMPs (envs/tetherball/dmp.py) against movement_primitives, and the imitation start."""

from __future__ import annotations

import numpy as np
import pytest

from rwdr.envs.tetherball.dmp import DMP
from rwdr.envs.tetherball.imitation import fit_demonstrations, regress_policy

J, NB = 4, 6


@pytest.fixture(scope="module")
def oracle_cls():
    """``movement_primitives.dmp.DMP``: the oracle (dev dependency, with pytransform3d)."""
    return pytest.importorskip("movement_primitives.dmp").DMP


def _oracle(oracle_cls, dmp: DMP, weights, start, goal):
    o = oracle_cls(
        J,
        execution_time=dmp.execution_time,
        dt=dmp.dt,
        n_weights_per_dim=NB,
        alpha_y=dmp.alpha_y,
        beta_y=dmp.beta_y,
    )
    o.set_weights(np.array(weights, dtype=float))
    o.configure(start_y=np.array(start, dtype=float), goal_y=np.array(goal, dtype=float))
    return o


def _problem(rng, n=5, scale=200.0):
    return rng.normal(size=(n, J * NB)) * scale, rng.normal(size=(n, J)), rng.normal(size=(n, J))


# ------------------------------------------------------------------------------ oracle
@pytest.mark.parametrize("execution_time, dt", [(1.0, 0.01), (0.7, 0.005), (2.0, 0.02)])
def test_rollout_matches_oracle_open_loop(oracle_cls, execution_time, dt):
    rng = np.random.default_rng(0)
    dmp = DMP(J, NB, execution_time, dt)
    W, S, G = _problem(rng)
    Y, Yd = dmp.rollout(W, S, G)
    assert Y.shape == Yd.shape == (5, dmp.n_steps, J) and Y.dtype == np.float64
    for b in range(5):
        o = _oracle(oracle_cls, dmp, W[b], S[b], G[b])
        assert o.forcing_term.alpha_z == pytest.approx(dmp.alpha_z, abs=1e-15)
        np.testing.assert_allclose(dmp.centers, o.forcing_term.centers, rtol=1e-13)
        np.testing.assert_allclose(dmp.widths, o.forcing_term.widths, rtol=1e-12)
        T, Y_ref = o.open_loop()  # default integrator (rk4-cython, = rk4)
        np.testing.assert_allclose(dmp.times, T, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Y[b], Y_ref, rtol=0, atol=1e-10)


def test_velocities_match_oracle_steps(oracle_cls):
    rng = np.random.default_rng(1)
    dmp = DMP(J, NB, 1.0, 0.01)
    W, S, G = _problem(rng, n=1)
    Y, Yd = dmp.rollout(W[0], S[0], G[0])
    o = _oracle(oracle_cls, dmp, W[0], S[0], G[0])
    o.reset()
    y, yd = S[0].copy(), np.zeros(J)
    np.testing.assert_array_equal(Yd[0], 0.0)
    for i in range(1, dmp.n_steps):
        y, yd = o.step(y, yd)
        np.testing.assert_allclose(Y[i], y, rtol=0, atol=1e-10)
        np.testing.assert_allclose(Yd[i], yd, rtol=0, atol=1e-9)


def test_imitate_matches_oracle(oracle_cls):
    rng = np.random.default_rng(2)
    dmp = DMP(J, NB, 1.0, 0.01)
    t = dmp.times[:, None]
    for trial in range(3):
        # A smooth demonstration (not a DMP rollout): random sinusoids plus a ramp.
        a, f, p = rng.normal(size=(3, J))
        demo = a * np.sin(2 * np.pi * (0.5 + abs(f)) * t + p) + rng.normal(size=J) * t
        reg = [0.0, 1e-10, 1e-3][trial]
        o = _oracle(oracle_cls, dmp, np.zeros(J * NB), np.zeros(J), np.zeros(J))
        o.imitate(dmp.times, demo, regularization_coefficient=reg)
        w = dmp.imitate(demo, regularization=reg)
        assert w.shape == (dmp.n_params,)
        np.testing.assert_allclose(w, o.get_weights(), rtol=1e-9, atol=1e-9 * np.abs(w).max())
        np.testing.assert_allclose(o.start_y, demo[0])
        np.testing.assert_allclose(o.goal_y, demo[-1])


# ---------------------------------------------------------------------------- properties
def test_round_trip_trajectory():
    """rollout(imitate(rollout(w))) reproduces the trajectory, better as dt shrinks."""
    rng = np.random.default_rng(3)
    W, S, G = _problem(rng)
    errors = []
    for dt in (0.01, 0.002):
        dmp = DMP(J, NB, 1.0, dt)
        Y, _ = dmp.rollout(W, S, G)
        Y2, _ = dmp.rollout(dmp.imitate(Y, goal=G), S, G)
        errors.append(np.abs(Y2 - Y).max() / np.ptp(Y, axis=1).max())
    assert errors[0] < 0.1 and errors[1] < 0.35 * errors[0], errors


def test_round_trip_weights_converge_with_dt():
    """imitate(rollout(w)) -> w as dt -> 0.

    Not exact at finite dt, in the package too: the demo's derivatives are finite differences,
    the package's RK4 evaluates the forcing term one step ahead (phase at t_i, not t_{i-1}), and
    imitation sets the final velocity and acceleration to 0 while a rollout still moves at tau.
    The first four weights per joint converge at O(dt); the last two (phase ~0.01-0.03, fitted
    mostly from the end of the movement) keep an error from the final-velocity convention.
    """
    rng = np.random.default_rng(4)
    W, S, G = _problem(rng, scale=100.0)
    errors = []
    for dt in (0.001, 0.0005):
        dmp = DMP(J, NB, 1.0, dt)
        Y, _ = dmp.rollout(W, S, G)
        W2 = dmp.imitate(Y, goal=G)
        err = np.abs(W2 - W).reshape(-1, J, NB).max(axis=(0, 1)) / np.abs(W).max()
        errors.append(err)
    assert errors[1][:4].max() < 0.1
    ratio = errors[1][:4] / errors[0][:4]
    assert np.all((ratio > 0.4) & (ratio < 0.6)), ratio  # first order in dt
    assert errors[1][4:].max() < 0.4


def test_zero_weights_converge_monotonically_to_goal():
    dmp = DMP(J, NB, 1.0, 0.01)
    start, goal = np.array([0.0, 1.0, -2.0, 0.5]), np.array([1.0, -1.0, 0.0, 0.5])
    Y, Yd = dmp.rollout(np.zeros(dmp.n_params), start, goal)
    np.testing.assert_array_equal(Y[0], start)
    np.testing.assert_allclose(Y[-1], goal, atol=1e-3 * np.abs(goal - start).max())
    moving = goal != start
    progress = (Y[:, moving] - start[moving]) / (goal - start)[moving]  # 0 -> 1
    assert np.all(np.diff(progress, axis=0) >= -1e-12)  # critically damped: no overshoot
    assert np.all(progress <= 1 + 1e-12)
    np.testing.assert_allclose(Y[:, ~moving], np.broadcast_to(start[~moving], (101, 1)), atol=1e-12)
    assert np.abs(Yd[-1]).max() < 0.05


def test_batched_equals_rows_and_broadcasts():
    rng = np.random.default_rng(5)
    dmp = DMP(J, NB, 1.0, 0.01)
    W, S, G = _problem(rng)
    Y, Yd = dmp.rollout(W, S, G)
    for b in range(5):
        y, yd = dmp.rollout(W[b], S[b], G[b])
        assert y.shape == (dmp.n_steps, J)
        np.testing.assert_allclose(Y[b], y, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Yd[b], yd, rtol=0, atol=1e-12)
    Yb, _ = dmp.rollout(W, S[0], G[0])  # unbatched start and goal are broadcast
    for b in range(5):
        np.testing.assert_allclose(Yb[b], dmp.rollout(W[b], S[0], G[0])[0], atol=1e-12)
    Wi = dmp.imitate(Y, goal=G)
    assert Wi.shape == (5, dmp.n_params)
    for b in range(5):
        np.testing.assert_allclose(Wi[b], dmp.imitate(Y[b], goal=G[b]), rtol=1e-12, atol=1e-9)


def test_attributes_and_defaults():
    dmp = DMP()
    assert (dmp.n_joints, dmp.n_basis, dmp.n_params, dmp.n_steps) == (4, 6, 24, 101)
    assert dmp.beta_y == 25.0 / 4 and dmp.alpha_z == pytest.approx(-np.log(0.01))
    np.testing.assert_allclose(dmp.times, np.linspace(0.0, 1.0, 101), atol=1e-15)
    assert dmp.phase(1.0) == pytest.approx(0.01)


def test_bad_inputs_raise():
    dmp = DMP(J, NB, 1.0, 0.01)
    w, s, g = np.zeros(24), np.zeros(J), np.ones(J)
    bad_calls = [
        (lambda: dmp.rollout(np.zeros(23), s, g), "weights"),
        (lambda: dmp.rollout(np.zeros((2, 4, 6)), s, g), "weights"),
        (lambda: dmp.rollout(np.full(24, np.nan), s, g), "weights"),
        (lambda: dmp.rollout(np.r_[np.inf, np.zeros(23)], s, g), "weights"),
        (lambda: dmp.rollout(w, np.zeros(3), g), "start"),
        (lambda: dmp.rollout(w, s, np.zeros((2, 5))), "goal"),
        (lambda: dmp.rollout(np.zeros((3, 24)), np.zeros((2, J)), g), "batch"),
        (lambda: dmp.imitate(np.zeros((100, J))), "positions"),
        (lambda: dmp.imitate(np.full((101, J), np.nan)), "positions"),
        (lambda: dmp.imitate(np.zeros((101, J)), goal=np.zeros(3)), "goal"),
        (lambda: dmp.imitate(np.zeros((101, J)), regularization=-1.0), "regularization"),
        (lambda: DMP(J, NB, 1.0, 0.03), "multiple"),
        (lambda: DMP(J, 1), "n_basis"),
        (lambda: DMP(0), "n_joints"),
        (lambda: DMP(dt=-0.01), "dt"),
    ]
    for call, word in bad_calls:
        with pytest.raises(ValueError, match=word):
            call()


# ---------------------------------------------------------------------------- imitation
def test_fit_demonstrations_equals_per_demo_imitate():
    rng = np.random.default_rng(6)
    dmp = DMP(J, NB, 1.0, 0.01)
    W, S, G = _problem(rng)
    Y, _ = dmp.rollout(W, S, G)
    fitted = fit_demonstrations(dmp, Y, S, G, regularization=1e-10)
    assert fitted.shape == (5, dmp.n_params)
    for b in range(5):
        np.testing.assert_allclose(fitted[b], dmp.imitate(Y[b], S[b], G[b]), atol=1e-9)
    np.testing.assert_allclose(
        fit_demonstrations(dmp, Y), dmp.imitate(Y), atol=1e-9
    )  # defaults: first / last points
    with pytest.raises(ValueError, match="trajectories"):
        fit_demonstrations(dmp, Y[0])
    with pytest.raises(ValueError, match="goals"):
        fit_demonstrations(dmp, Y, S, G[:4])


def test_regress_policy_recovers_planted_map():
    rng = np.random.default_rng(7)
    n, d, p = 2000, 5, 24
    S = rng.normal(size=(n, d)) * rng.uniform(0.5, 3.0, size=d) + rng.normal(size=d)
    k_true, K_true = rng.normal(size=p) * 10, rng.normal(size=(p, d))
    noise = 0.01
    Theta = k_true + S @ K_true.T + noise * rng.normal(size=(n, p))
    k, K, Sigma = regress_policy(S, Theta, ridge=1e-10, min_variance=0.0)
    assert k.shape == (p,) and K.shape == (p, d) and Sigma.shape == (p, p)
    X = np.c_[np.ones(n), S]
    coef, *_ = np.linalg.lstsq(X, Theta, rcond=None)
    np.testing.assert_allclose(k, coef[0], atol=1e-7)
    np.testing.assert_allclose(K, coef[1:].T, atol=1e-7)
    np.testing.assert_allclose(K, K_true, atol=5 * noise / np.sqrt(n) * 10)
    np.testing.assert_allclose(np.diag(Sigma), noise**2, rtol=0.15)
    resid = Theta - X @ coef
    np.testing.assert_allclose(Sigma, resid.T @ resid / (n - 1), rtol=1e-6, atol=1e-12)


def test_regress_policy_sigma_positive_definite_with_few_demos():
    rng = np.random.default_rng(8)
    n, d, p = 20, 20, 24  # the paper's 20 demonstrations, 20 context variables: N < d + 1
    S, Theta = rng.normal(size=(n, d)), rng.normal(size=(n, p)) * 50
    k, K, Sigma = regress_policy(S, Theta, ridge=1e-8, min_variance=1e-4)
    assert np.isfinite(k).all() and np.isfinite(K).all()
    np.testing.assert_array_equal(Sigma, Sigma.T)
    assert np.linalg.eigvalsh(Sigma).min() >= 1e-4 * (1 - 1e-6)
    np.linalg.cholesky(Sigma)
    # Collinear (duplicated) contexts: still finite and positive definite.
    k, K, Sigma = regress_policy(np.c_[S, S], Theta, ridge=0.0, min_variance=1e-4)
    assert np.isfinite(K).all()
    np.linalg.cholesky(Sigma)
    # A huge ridge shrinks K to ~0 but not the (unpenalised) intercept: k = mean - K mean(s).
    k, K, _ = regress_policy(S[:, :3], Theta, ridge=1e3, min_variance=1e-4)
    np.testing.assert_allclose(K, 0.0, atol=1e-2 * np.abs(Theta).max())  # huge ridge kills K
    np.testing.assert_allclose(k, Theta.mean(axis=0) - K @ S[:, :3].mean(axis=0), atol=1e-8)


def test_regress_policy_validates():
    S, Theta = np.zeros((10, 3)), np.zeros((10, 24))
    for call, word in [
        (lambda: regress_policy(S[:, 0], Theta), "contexts"),
        (lambda: regress_policy(S, Theta[:9]), "weights"),
        (lambda: regress_policy(S, Theta[:, 0]), "weights"),
        (lambda: regress_policy(np.full((10, 3), np.nan), Theta), "contexts"),
        (lambda: regress_policy(S, Theta, ridge=-1.0), "ridge"),
        (lambda: regress_policy(S, Theta, min_variance=-1.0), "min_variance"),
    ]:
        with pytest.raises(ValueError, match=word):
            call()
