"""Item 3: the REPS dual, torch L-BFGS against scipy's L-BFGS-B on the same dual."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from rwdr.bench.common import Section, Sizes, median, side_by_side, spread, table, yes_no
from rwdr.objectives import (
    DualSolverOptions,
    fit_feature_scaling,
    return_to_go_advantage_terms,
    solve_reps_dual,
)


# ------------------------------------------------------------------------------ 3. the dual
@dataclass
class DualProblem:
    """The REPS dual of one batch as :func:`solve_reps_dual` receives it."""

    advantage: object  # AffineAdvantage in standardised features
    epsilon: float
    ridge: float
    solver: DualSolverOptions


def pixelworld_dual(samples, cfg) -> DualProblem:
    """return-to-go dual on raw pixels (``reducer=none`` without time features): v has 442."""
    psi = samples.get("observation").double()
    psi_next = samples.get(("next", "observation")).double()
    scaling = fit_feature_scaling(psi, psi_next)
    advantage = return_to_go_advantage_terms(
        scaling.transform(psi), scaling.transform(psi_next), samples.get("return_to_go")
    )
    return DualProblem(
        advantage, cfg.algo.epsilon, cfg.algo.ridge, DualSolverOptions(**cfg.algo.solver)
    )


def scaled_terms(problem: DualProblem) -> tuple[np.ndarray, np.ndarray]:
    """(b_s, A): the returns centred and scaled as :func:`solve_reps_dual` scales them."""
    b = problem.advantage.b
    return ((b - b.mean()) / b.std(correction=0)).numpy(), problem.advantage.A.numpy()


def numpy_dual(x: np.ndarray, b: np.ndarray, A: np.ndarray, epsilon: float, ridge: float):
    """g(eta, v) and its gradient, x = [eta, v]; the same dual (ridge on every v entry)."""
    eta, v = x[0], x[1:]
    delta = b + A @ v
    z = delta / eta
    z_max = z.max()
    e = np.exp(z - z_max)
    mean_e = e.mean()
    log_mean_exp = z_max + math.log(mean_e)
    p = e / e.sum()
    g = eta * epsilon + eta * log_mean_exp + ridge * (v @ v)
    grad = np.empty_like(x)
    grad[0] = epsilon + log_mean_exp - (p @ delta) / eta
    grad[1:] = A.T @ p + 2.0 * ridge * v
    return g, grad


def scipy_solve(problem: DualProblem, b: np.ndarray, A: np.ndarray, max_iter: int):
    from scipy.optimize import minimize

    x0 = np.zeros(A.shape[1] + 1)
    x0[0] = 1.0
    result = minimize(
        numpy_dual,
        x0,
        args=(b, A, problem.epsilon, problem.ridge),
        jac=True,
        method="L-BFGS-B",
        bounds=[(1e-10, None)] + [(None, None)] * A.shape[1],
        options={
            "maxiter": max_iter,
            "maxfun": int(max_iter * 1.25) + 1,
            "maxcor": 100,
            "ftol": 1e-15,
            "gtol": 1e-9,
        },
    )
    return result


def item_dual(samples, cfg, sizes: Sizes, repeats: int) -> tuple[Section, torch.Tensor]:
    from threadpoolctl import threadpool_limits

    problem = pixelworld_dual(samples, cfg)
    b, A = scaled_terms(problem)
    shift = float(problem.advantage.b.mean())
    scale = float(problem.advantage.b.std(correction=0))
    results = {}

    def torch_side():
        results["torch"] = solve_reps_dual(
            problem.advantage, problem.epsilon, ridge=problem.ridge, solver=problem.solver
        )

    def scipy_side():
        results["scipy"] = scipy_solve(problem, b, A, sizes.scipy_max_iter)

    with threadpool_limits(1):
        times = side_by_side({"torch": torch_side, "scipy": scipy_side}, repeats)
    ours, theirs = results["torch"], results["scipy"]
    ours_scaled = (float(ours["dual"]) - shift) / scale  # solve_reps_dual reports original units
    theirs_scaled = float(theirs.fun)
    relative = abs(ours_scaled - theirs_scaled) / abs(theirs_scaled)
    ratio = median(times["torch"]) / median(times["scipy"])
    met = ratio <= 1 and relative <= 1e-6
    n, q = A.shape
    lower = "torch" if ours_scaled < theirs_scaled else "scipy"
    body = [
        f"The return-to-go dual of a pixelworld batch of the initial controller: {n:,} samples, "
        f"v over the constant and the {q - 1} raw pixels ({q} entries before the constant "
        f"columns are dropped by the standardisation), epsilon = {problem.epsilon}, ridge = "
        f"{problem.ridge}; median of {repeats} solves per side, one thread each "
        "(threadpoolctl for numpy's BLAS). torch: `rwdr.objectives.solve_reps_dual` (L-BFGS with "
        "strong Wolfe on a whitened v, exact eta steps, float64); scipy: "
        "`scipy.optimize.minimize(method='L-BFGS-B')` on the same standardised and scaled dual "
        "with its analytic gradient (numpy, float64), eta >= 1e-10, maxcor = 100, ftol = 1e-15, "
        "gtol = 1e-9.",
        "",
        *table(
            ["solver", "s (median)", "range (s)", "iterations", "dual (scaled units)", "KL"],
            [
                [
                    "torch L-BFGS (`solve_reps_dual`)",
                    f"{median(times['torch']):.3f}",
                    spread(times["torch"]),
                    int(ours["num_iter"]),
                    f"{ours_scaled:.10f}",
                    f"{float(ours['kl']):.6f}",
                ],
                [
                    "scipy L-BFGS-B",
                    f"{median(times['scipy']):.3f}",
                    spread(times["scipy"]),
                    f"{theirs.nit} ({theirs.message if isinstance(theirs.message, str) else ''})",
                    f"{theirs_scaled:.10f}",
                    "",
                ],
            ],
        ),
        "",
        *table(
            ["item", "measured", "baseline", "ratio", "target", "met?"],
            [
                [
                    "dual solve time, torch vs scipy",
                    f"{median(times['torch']):.3f} s",
                    f"{median(times['scipy']):.3f} s",
                    f"{ratio:.2f}",
                    "<= 1, same optimum (relative 1e-6)",
                    yes_no(met),
                ],
                [
                    "same optimum",
                    f"relative difference {relative:.1e} (lower: {lower})",
                    "",
                    "",
                    "<= 1e-6",
                    yes_no(relative <= 1e-6),
                ],
            ],
        ),
    ]
    section = Section(
        "3. The REPS dual: torch L-BFGS vs scipy L-BFGS-B",
        body,
        f"torch {median(times['torch']):.3f} s vs scipy {median(times['scipy']):.3f} s "
        f"(ratio {ratio:.2f}), optima differ by {relative:.1e}",
        {"ratio": ratio, "relative": relative},
    )
    return section, ours["weights"]
