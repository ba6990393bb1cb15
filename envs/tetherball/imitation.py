"""Imitation start of tetherball's upper-level policy (paper Sec. IV-B), pure numpy.

The paper initialises ``pi(theta | s) = N(k + K phi(s), Sigma)`` (full covariance) from 20
demonstrations in random contexts: each demonstration's DMP weights ``theta_i`` are fitted
(:func:`fit_demonstrations`, :meth:`rwdr.envs.tetherball.dmp.DMP.imitate`), then regressed on the
contexts ``s_i`` (:func:`regress_policy`).

Choices of :func:`regress_policy` (the same conventions as the controller's weighted ML refit,
``rwdr.policies`` / docs/method.md, "Pixelworld", with uniform weights):

* Features ``X = [1, s]`` (intercept first). ``[k K] = argmin sum_i |theta_i - k - K s_i|^2 +
  lam |K|_F^2`` with the *relative* ridge ``lam = ridge * trace(X^T X) / (d + 1)``; the intercept
  is not penalised (shrinking it would pull the mean weights towards 0 for uncentred contexts).
  Singular systems fall back on the pseudo-inverse. The ridge is scale-relative, not
  per-feature: contexts of very different scales are best standardised by the caller.
* ``Sigma = R^T R / max(N - 1, 1) + min_variance * I`` with residuals ``R = Theta - X [k K]^T``
  (the unbiased covariance for uniform weights, ``Z = (N - 1) / N`` in the weighted-ML formula),
  symmetrised. With ``N <= d + 1`` (e.g. 20 demonstrations, 20 context variables plus the
  intercept) the regression interpolates, ``R`` is ~0, and ``Sigma`` is essentially
  ``min_variance * I``: ``min_variance`` then *is* the initial exploration noise.
"""

from __future__ import annotations

import math

import numpy as np

from rwdr.envs.tetherball.dmp import DMP

__all__ = ["fit_demonstrations", "regress_policy"]


def fit_demonstrations(
    dmp: DMP,
    trajectories,
    starts=None,
    goals=None,
    regularization: float = 1e-10,
) -> np.ndarray:
    """DMP weights of N demonstrations.

    Args:
        dmp: the primitive (its ``times`` are the demonstrations' sample times).
        trajectories: [N, n_steps, J] joint positions.
        starts, goals: [N, J]; default each trajectory's first / last point.
        regularization: ridge coefficient of :meth:`DMP.imitate`.

    Returns:
        weights [N, n_params].

    Raises:
        ValueError: on wrong shapes or non-finite values.
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[1:] != (dmp.n_steps, dmp.n_joints) or traj.shape[0] < 1:
        raise ValueError(
            f"trajectories must have shape [N, {dmp.n_steps}, {dmp.n_joints}], "
            f"got {list(traj.shape)}"
        )
    n = traj.shape[0]
    for name, value in (("starts", starts), ("goals", goals)):
        if value is not None and np.shape(value) != (n, dmp.n_joints):
            raise ValueError(
                f"{name} must have shape [{n}, {dmp.n_joints}], got {list(np.shape(value))}"
            )
    return dmp.imitate(traj, start=starts, goal=goals, regularization=regularization)


def regress_policy(
    contexts, weights, ridge: float = 1e-8, min_variance: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear-Gaussian policy ``N(k + K s, Sigma)`` fitted to (context, weights) pairs.

    Args:
        contexts: [N, d] (d >= 0), the features the policy will see.
        weights: [N, p] DMP weights.
        ridge: relative ridge >= 0 on K (see the module docstring).
        min_variance: >= 0, added to the diagonal of Sigma (> 0 makes Sigma positive definite
            whatever N).

    Returns:
        k [p], K [p, d], Sigma [p, p] (symmetric), float64.

    Raises:
        ValueError: on wrong shapes, non-finite values or negative ``ridge`` / ``min_variance``.
    """
    S = np.asarray(contexts, dtype=np.float64)
    Theta = np.asarray(weights, dtype=np.float64)
    if S.ndim != 2 or S.shape[0] < 1:
        raise ValueError(f"contexts must have shape [N, d] with N >= 1, got {list(S.shape)}")
    n, d = S.shape
    if Theta.ndim != 2 or Theta.shape[0] != n or Theta.shape[1] < 1:
        raise ValueError(f"weights must have shape [{n}, p] with p >= 1, got {list(Theta.shape)}")
    for name, arr in (("contexts", S), ("weights", Theta)):
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} must be finite")
    for name, value in (("ridge", ridge), ("min_variance", min_variance)):
        if not (math.isfinite(float(value)) and float(value) >= 0.0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    p = Theta.shape[1]

    X = np.concatenate([np.ones((n, 1)), S], axis=1)  # [N, d + 1]
    gram = X.T @ X
    rhs = X.T @ Theta
    penalty = np.ones(d + 1)
    penalty[0] = 0.0
    gram = gram + np.diag(penalty * (float(ridge) * np.trace(gram) / (d + 1)))
    try:
        coef = np.linalg.solve(gram, rhs)  # [d + 1, p]
        if not np.isfinite(coef).all():
            raise np.linalg.LinAlgError("non-finite solution")
    except np.linalg.LinAlgError:
        coef = np.linalg.pinv(gram, hermitian=True) @ rhs
    k, K = coef[0].copy(), coef[1:].T.copy()

    R = Theta - X @ coef
    Sigma = R.T @ R / max(n - 1, 1)
    Sigma = 0.5 * (Sigma + Sigma.T) + float(min_variance) * np.eye(p)
    return k, K, Sigma
