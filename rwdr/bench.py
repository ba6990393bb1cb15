"""``python -m rwdr.bench``: how fast rwdr runs the paper's experiments, measured side by side.

``make bench`` runs every item of issue 6 in one process, prints a progress line per item and
writes the tables to ``docs/benchmarks.md``:

1. collection of one pixelworld batch by the TorchRL Collector against a raw batched torch loop;
2. one pixelworld iteration split into collect, dual, reducer fit, policy refit and evaluation;
3. the REPS dual, torch L-BFGS against scipy's L-BFGS-B on the same dual;
4. the rwPCA fit against scikit-learn's PCA;
5. batched pixelworld against Gymnasium's SyncVectorEnv;
6. the wall time of one trial per Fig. 4 method, and the projected time of the whole sweep;
7. the peak memory of pixelworld runs.

The machine is shared and noisy: each comparison runs both sides in turn, ``--repeats`` times,
and reports the medians and their ratio. ``--quick`` shrinks every size (a smoke run whose
numbers mean nothing; the test suite uses it). One torch thread throughout, as a sweep job has.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
warnings.filterwarnings("ignore", category=DeprecationWarning, message=r"Creating .*WeightUpdater")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torchrl  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from tensordict.nn import (  # noqa: E402
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
)
from torchrl.collectors import Collector  # noqa: E402
from torchrl.modules import IndependentNormal  # noqa: E402

from envs.pixelworld import PixelWorldDynamics, PixelWorldEnv, row_seeds  # noqa: E402
from rwdr.builders import (  # noqa: E402
    EVAL_SEED_OFFSET,
    algorithm_options,
    build_reducer,
    make_collector,
    make_head,
    make_trust_region,
)
from rwdr.evaluate import evaluate  # noqa: E402
from rwdr.objectives import (  # noqa: E402
    fit_feature_scaling,
    make_algorithm,
    return_to_go_advantage_terms,
    solve_reps_dual,
)
from rwdr.policies import LinearGaussianHead, make_policy  # noqa: E402
from rwdr.reducers import ReturnWeightedPCA, make_reducer  # noqa: E402
from rwdr.refit import RefitStepper, episode_batch  # noqa: E402
from rwdr.tasks import make_task  # noqa: E402
from rwdr.train import run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
METHODS = ("none", "pre_pca", "cmi", "pca", "rwpca", "ddpg")
SUCCESS_KEYS = {"coin_rate": "coin_collected", "delivery_rate": "delivered"}


# ------------------------------------------------------------------------------------ sizes
@dataclass(frozen=True)
class Sizes:
    """Every size the bench uses; ``QUICK`` is a smoke run, ``FULL`` the paper's protocol."""

    episodes: int  # pixelworld rows per batch (paper: 25)
    horizon: int  # steps per episode (paper: 1000)
    eval_episodes: int  # noise-free evaluation rows (paper: 1000)
    env_batches: tuple[int, ...]  # item 5
    env_seconds: float  # item 5, per timed window
    trial_iterations: int  # item 6: iterations actually run per method
    trial_overrides: tuple[str, ...] = ()  # item 6 and 7: extra config overrides
    sweep_iterations: int = 50  # the protocol that item 6 projects to
    sweep_eval_every: int = 5
    sweep_seeds: int = 20
    sweep_jobs: int = 2  # one job per core
    memory_runs: tuple[str, ...] = ("rwpca", "pre_pca")
    memory_iterations: int = 2
    memory_limit_gb: float = 2.0
    scipy_max_iter: int = 15000  # item 3


FULL = Sizes(
    episodes=25,
    horizon=1000,
    eval_episodes=1000,
    env_batches=(25, 1000),
    env_seconds=2.0,
    trial_iterations=4,
)
QUICK = Sizes(
    episodes=4,
    horizon=40,
    eval_episodes=8,
    env_batches=(25, 100),
    env_seconds=0.05,
    trial_iterations=2,
    trial_overrides=("reducer.pretrain_samples=200", "reducer.landmarks=40", "algo.max_iter=20"),
    memory_runs=("rwpca",),
    memory_iterations=1,
    scipy_max_iter=20,
)


def task_overrides(sizes: Sizes) -> list[str]:
    return [
        f"task.episodes={sizes.episodes}",
        f"task.horizon={sizes.horizon}",
        f"eval.episodes={sizes.eval_episodes}",
    ]


def pixelworld_config(sizes: Sizes, *overrides: str):
    """The run config ``python -m rwdr.train`` would get (no TensorBoard, no progress bar)."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(
            "config",
            overrides=[
                *task_overrides(sizes),
                "log.tensorboard=false",
                "log.progress=false",
                *sizes.trial_overrides,
                *overrides,
            ],
        )


# ----------------------------------------------------------------------------------- timing
def side_by_side(candidates: dict[str, Callable[[], object]], repeats: int) -> dict[str, list]:
    """Wall times of each candidate, run in turn ``repeats`` times after one warm-up each."""
    for fn in candidates.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(repeats):
        for name, fn in candidates.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return times


def median(values) -> float:
    return statistics.median(values)


def spread(values) -> str:
    """``min-max`` of the repeats, to show the noise next to a median."""
    return f"{min(values):.3g}-{max(values):.3g}"


def yes_no(met: bool) -> str:
    return "**met**" if met else "**not met**"


@dataclass
class Section:
    """One item of the report: a title, a markdown body, and its one-line console summary."""

    title: str
    body: list[str]
    summary: str
    extra: dict = field(default_factory=dict)


def table(header: list[str], rows: list[list]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return lines


# ------------------------------------------------------------------------ shared pixelworld
def initial_batch(sizes: Sizes, seed: int = 0):
    """One collected batch of the initial controller (zero mean, unit std) on raw pixels."""
    env = PixelWorldEnv(sizes.episodes, seed=seed)
    head = LinearGaussianHead(env.params.n_features, 2)
    policy = make_policy(make_reducer("none", None), head)
    collector = make_collector(env, policy, sizes.episodes * sizes.horizon)
    batch = next(iter(collector)).clone()
    collector.shutdown()
    return batch


def fitted_rwpca(samples) -> ReturnWeightedPCA:
    """rwPCA as after a first refit: fitted on a batch with uniform weights."""
    reducer = ReturnWeightedPCA(n_features=samples.get("observation").shape[1])
    return reducer.fit(samples.get("observation"))


# ------------------------------------------------------------------------ 1. collection
def sequential_policy(reducer, head):
    """The policy as it was built before issue 6: reducer -> head -> sampler as three modules."""
    sampler = ProbabilisticTensorDictModule(
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=IndependentNormal,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )
    return ProbabilisticTensorDictSequential(
        TensorDictModule(reducer, in_keys=["observation"], out_keys=["features"]),
        TensorDictModule(head, in_keys=["features"], out_keys=["loc", "scale"]),
        sampler,
        selected_out_keys=["loc", "scale", "action", "action_log_prob"],
    )


def raw_rollout(dynamics: PixelWorldDynamics, seed: int, reducer, head, rows: int, steps: int):
    """The same batch as the Collector's, by a plain loop over the dynamics and the controller.

    Every entry the Collector stores is stored here too (into preallocated [B, T, ...]
    tensors), finished rows restart, and each row draws from its own stream as the env's do.
    """
    generators = [torch.Generator().manual_seed(s) for s in row_seeds(seed, rows)]
    n = dynamics.params.n_features
    out = {
        "observation": torch.empty(rows, steps, n),
        "next_observation": torch.empty(rows, steps, n),
        "state": torch.empty(rows, steps, 4),
        "next_state": torch.empty(rows, steps, 4),
        "step_count": torch.empty(rows, steps, dtype=torch.long),
        "next_step_count": torch.empty(rows, steps, dtype=torch.long),
        "action": torch.empty(rows, steps, 2),
        "loc": torch.empty(rows, steps, 2),
        "scale": torch.empty(rows, steps, 2),
        "action_log_prob": torch.empty(rows, steps),
        "reward": torch.empty(rows, steps),
        **{
            key: torch.zeros(rows, steps, dtype=torch.bool)
            for key in ("terminated", "truncated", "delivered", "coin_collected", "bumped")
        },
    }
    state = dynamics.sample_initial(generators)
    observation = dynamics.observe(state)
    with torch.no_grad():
        for t in range(steps):
            out["observation"][:, t] = observation
            out["state"][:, t] = state.as_vector()
            out["step_count"][:, t] = state.step
            loc, scale = head(reducer(observation))
            dist = IndependentNormal(loc, scale)
            action = dist.rsample()
            out["action"][:, t], out["loc"][:, t], out["scale"][:, t] = action, loc, scale
            out["action_log_prob"][:, t] = dist.log_prob(action)
            result = dynamics.step(state, action)
            state, observation = result.state, dynamics.observe(result.state)
            out["next_observation"][:, t] = observation
            out["next_state"][:, t] = state.as_vector()
            out["next_step_count"][:, t] = state.step
            out["reward"][:, t] = result.reward
            for key in ("terminated", "truncated", "delivered", "coin_collected", "bumped"):
                out[key][:, t] = getattr(result, key)
            done = (result.terminated | result.truncated).nonzero().flatten().tolist()
            if done:
                fresh = dynamics.sample_initial([generators[i] for i in done])
                index = torch.tensor(done)
                state.agent[index], state.hole[index] = fresh.agent, fresh.hole
                state.has_coin[index], state.step[index] = fresh.has_coin, fresh.step
                observation = dynamics.observe(state)
    return out


def per_step_costs(env: PixelWorldEnv, policy, reducer, head, calls: int) -> dict[str, float]:
    """Microseconds per call of the pieces of one collected step."""
    td = policy(env.reset())
    state, action = env._state, td.get("action")
    observation = td.get("observation")

    def controller():
        loc, scale = head(reducer(observation))
        dist = IndependentNormal(loc, scale)
        dist.log_prob(dist.rsample())

    pieces = {
        "dynamics (step + render)": lambda: env.dynamics.observe(
            env.dynamics.step(state, action).state
        ),
        "controller (reducer, head, sample, log-prob)": controller,
        "TorchRL env.step_and_maybe_reset": lambda: env.step_and_maybe_reset(td.clone(False)),
        "policy module (TensorDict in and out)": lambda: policy(td),
    }
    costs = {}
    for name, fn in pieces.items():
        fn()
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        costs[name] = (time.perf_counter() - start) / calls * 1e6
    return costs


def item_collection(sizes: Sizes, repeats: int) -> Section:
    rows, steps = sizes.episodes, sizes.horizon
    batch = initial_batch(sizes)
    samples = episode_batch(batch, {}).samples
    reducer = fitted_rwpca(samples)
    head = LinearGaussianHead(reducer.n_components, 2)
    policy = make_policy(reducer, head)
    collector = make_collector(PixelWorldEnv(rows, seed=1), policy, rows * steps)
    legacy_env = PixelWorldEnv(rows, seed=1)
    legacy = Collector(  # TorchRL's defaults and the three-module policy: the starting point
        legacy_env,
        sequential_policy(reducer, head),
        frames_per_batch=rows * steps,
        total_frames=-1,
        reset_at_each_iter=True,
        track_traj_ids=False,
        auto_register_policy_transforms=False,
    )
    ours, before = iter(collector), iter(legacy)
    dynamics = PixelWorldDynamics()
    times = side_by_side(
        {
            "raw": lambda: raw_rollout(dynamics, 1, reducer, head, rows, steps),
            "collector": lambda: next(ours),
            "legacy": lambda: next(before),
        },
        repeats,
    )
    collector.shutdown()
    legacy.shutdown()
    frames = rows * steps
    rate = {name: frames / median(t) for name, t in times.items()}
    ratio = rate["collector"] / rate["raw"]
    costs = per_step_costs(PixelWorldEnv(rows, seed=2), policy, reducer, head, max(steps, 200))
    body = [
        f"One batch of {rows} episodes x {steps} steps ({frames:,} frames) of the stochastic "
        f"controller on rwPCA features ({reducer.n_components} dimensions, fitted on a first "
        f"batch), median of {repeats} batches per side, run in turn.",
        "",
        *table(
            ["collection", "frames/s", "s per batch (median)", "range (s)", "vs raw loop"],
            [
                [
                    "raw batched torch loop (same dynamics, controller, stored entries)",
                    f"{rate['raw']:,.0f}",
                    f"{median(times['raw']):.3f}",
                    spread(times["raw"]),
                    "1.00x",
                ],
                [
                    "TorchRL Collector, `rwdr.builders.make_collector` + `LinearGaussianPolicy`",
                    f"{rate['collector']:,.0f}",
                    f"{median(times['collector']):.3f}",
                    spread(times["collector"]),
                    f"{ratio:.2f}x",
                ],
                [
                    "TorchRL Collector defaults + ProbabilisticTensorDictSequential (before)",
                    f"{rate['legacy']:,.0f}",
                    f"{median(times['legacy']):.3f}",
                    spread(times["legacy"]),
                    f"{rate['legacy'] / rate['raw']:.2f}x",
                ],
            ],
        ),
        "",
        *table(
            ["item", "measured", "baseline", "ratio", "target", "met?"],
            [
                [
                    "Collector throughput vs raw loop",
                    f"{rate['collector']:,.0f} frames/s",
                    f"{rate['raw']:,.0f} frames/s",
                    f"{ratio:.2f}x",
                    ">= 0.5x",
                    yes_no(ratio >= 0.5),
                ]
            ],
        ),
        "",
        f"Where a collected step's time goes (microseconds per call, B = {rows}). The TorchRL "
        "env step includes the dynamics and the policy module the controller; the Collector "
        f"spends {median(times['collector']) / steps * 1e6:.0f} us per step in all, its own "
        "bookkeeping being what the env step and the policy module leave:",
        "",
        *table(
            ["piece", "us per step"],
            [[name, f"{value:.0f}"] for name, value in costs.items()],
        ),
    ]
    return Section(
        "1. Collection: TorchRL Collector vs a raw batched torch loop",
        body,
        f"Collector {rate['collector']:,.0f} frames/s vs raw {rate['raw']:,.0f} ({ratio:.2f}x)",
        {"ratio": ratio},
    )


# ------------------------------------------------------------------------ 2. one iteration
class Stopwatch:
    """Wraps a callable and sums the seconds spent in it."""

    def __init__(self, fn):
        self.fn = fn
        self.seconds = 0.0

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start


def item_iteration(sizes: Sizes, repeats: int) -> Section:
    """The pieces of :func:`rwdr.train.run` for rwPCA + REPS, each phase timed on its own."""
    cfg = pixelworld_config(sizes, "reducer=rwpca")
    torch.manual_seed(cfg.seed)
    task = make_task(cfg.task, torch.device(cfg.device))
    reducer = build_reducer(cfg, task)
    head = make_head(cfg, reducer.n_components, task.n_actions)
    policy = make_policy(reducer, head)
    algorithm = Stopwatch(make_algorithm(cfg.algo.name, **algorithm_options(cfg)))
    collector = make_collector(
        task.make_env(task.episodes, cfg.seed), policy, task.episodes * task.horizon
    )
    eval_env = task.make_env(cfg.eval.episodes, cfg.seed + EVAL_SEED_OFFSET)
    stepper = RefitStepper(
        algorithm,
        reducer,
        head,
        task.horizon,
        task.success_keys,
        cfg.algo.time_features,
        trust_region=make_trust_region(cfg),
    )
    reducer.fit = Stopwatch(reducer.fit)
    head.fit = Stopwatch(head.fit)
    iterations = max(repeats, 2) + 1
    phases = {name: [] for name in ("collect", "dual", "reducer fit", "policy refit", "rest")}
    evaluations, dims = [], []
    batches = iter(collector)
    for _ in range(iterations):
        algorithm.seconds = reducer.fit.seconds = head.fit.seconds = 0.0
        start = time.perf_counter()
        batch = next(batches)
        collected = time.perf_counter()
        stepper.step(None, batch)
        refit = time.perf_counter() - collected
        phases["collect"].append(collected - start)
        phases["dual"].append(algorithm.seconds)
        phases["reducer fit"].append(reducer.fit.seconds)
        phases["policy refit"].append(head.fit.seconds)
        phases["rest"].append(refit - algorithm.seconds - reducer.fit.seconds - head.fit.seconds)
        dims.append(reducer.n_components)
        start = time.perf_counter()
        evaluate(eval_env, policy, task.horizon, task.success_keys)
        evaluations.append(time.perf_counter() - start)
    collector.shutdown()
    first = {name: values[0] for name, values in phases.items()}
    later = {name: median(values[1:]) for name, values in phases.items()}
    total_first, total_later = sum(first.values()), sum(later.values())
    labels = {
        "collect": "collect (Collector, one batch)",
        "dual": "REPS dual (features standardised, L-BFGS, weights)",
        "reducer fit": "rwPCA fit",
        "policy refit": "controller refit (weighted ML)",
        "rest": "rest of the refit (episode split, reduced features, KL)",
    }
    rows = [
        [
            labels[name],
            f"{first[name]:.3f}",
            f"{later[name]:.3f}",
            f"{later[name] / total_later:.0%}",
        ]
        for name in phases
    ]
    rows.append(["**iteration, evaluation aside**", f"{total_first:.3f}", f"{total_later:.3f}", ""])
    rows.append(
        [
            f"evaluation ({cfg.eval.episodes} noise-free episodes; every {cfg.eval.every} it.)",
            f"{evaluations[0]:.3f}",
            f"{median(evaluations[1:]):.3f}",
            "",
        ]
    )
    body = [
        f"rwPCA + REPS, {task.episodes} episodes x {task.horizon} steps per iteration (the "
        f"default config), {iterations} iterations; iteration 1 still has the identity reducer "
        f"(a {task.n_features + 3}-feature dual), the later ones {dims[0]}-{dims[-1]} "
        "dimensions (median over iterations 2 on). Seconds:",
        "",
        *table(["phase", "iteration 1", "later (median)", "share (later)"], rows),
        "",
        *table(
            ["item", "measured", "baseline", "ratio", "target", "met?"],
            [
                [
                    "one iteration, evaluation aside",
                    f"{total_later:.3f} s",
                    "-",
                    "-",
                    "<= 0.5 s",
                    yes_no(total_later <= 0.5),
                ]
            ],
        ),
    ]
    return Section(
        "2. One pixelworld iteration, phase by phase",
        body,
        f"iteration {total_later:.3f} s (collect {later['collect']:.3f}, dual {later['dual']:.3f},"
        f" rwPCA {later['reducer fit']:.3f}), evaluation {median(evaluations[1:]):.3f} s",
        {"iteration": total_later},
    )


# ------------------------------------------------------------------------------ 3. the dual
@dataclass
class DualProblem:
    """The REPS dual of one batch as :func:`solve_reps_dual` receives it."""

    advantage: object  # AffineAdvantage in standardised features
    epsilon: float
    ridge: float
    max_iter: int


def pixelworld_dual(samples, cfg) -> DualProblem:
    """return-to-go dual on raw pixels (``reducer=none`` without time features): v has 442."""
    psi = samples.get("observation").double()
    psi_next = samples.get(("next", "observation")).double()
    scaling = fit_feature_scaling(psi, psi_next)
    advantage = return_to_go_advantage_terms(
        scaling.transform(psi), scaling.transform(psi_next), samples.get("return_to_go")
    )
    return DualProblem(advantage, cfg.algo.epsilon, cfg.algo.ridge, cfg.algo.max_iter)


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
            problem.advantage, problem.epsilon, ridge=problem.ridge, max_iter=problem.max_iter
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


# --------------------------------------------------------------------------------- 4. rwPCA
def covariance_products(phi: torch.Tensor, repeats: int) -> dict[str, list[float]]:
    """Seconds of X^T X for the centred float64 pixels: torch's BLAS against numpy's."""
    from threadpoolctl import threadpool_limits

    centred = phi.double() - phi.double().mean(0)
    array = centred.numpy()
    with threadpool_limits(1):
        return side_by_side(
            {
                f"torch `X.T @ X` ({torch_blas()})": lambda: centred.T @ centred,
                f"numpy `X.T @ X` ({numpy_blas()})": lambda: array.T @ array,
            },
            repeats,
        )


def torch_blas() -> str:
    return "MKL" if torch.backends.mkl.is_available() else "torch's BLAS"


def numpy_blas() -> str:
    from threadpoolctl import threadpool_info

    apis = {info["internal_api"] for info in threadpool_info() if info["user_api"] == "blas"}
    return "OpenBLAS" if "openblas" in apis else "/".join(sorted(apis)) or "numpy's BLAS"


def item_rwpca(samples, weights: torch.Tensor, repeats: int) -> Section:
    from sklearn.decomposition import PCA as SklearnPCA
    from threadpoolctl import threadpool_limits

    phi = samples.get("observation")
    fitted = {}

    def ours():
        fitted["ours"] = ReturnWeightedPCA(n_features=phi.shape[1]).fit(phi, weights)

    def sklearn(solver):
        def fit():
            w = (weights / weights.mean()).numpy()
            # D Phi (the paper's Cov(D Phi)) in numpy, the baseline's own library: forming it
            # with torch's float32 -> float64 cast took 3-5x longer on this machine
            rows = np.multiply(phi.numpy(), w[:, None])
            fitted[solver] = SklearnPCA(n_components=0.99, svd_solver=solver).fit(rows)

        return fit

    with threadpool_limits(1):
        times = side_by_side(
            {"ours": ours, "auto": sklearn("auto"), "covariance_eigh": sklearn("covariance_eigh")},
            repeats,
        )
    reducer = fitted["ours"]
    reference = fitted["covariance_eigh"]
    same_n = reducer.n_components == reference.n_components_
    ratio_gap = float(
        np.abs(reducer.explained_variance_ratio.numpy() - reference.explained_variance_ratio_).max()
    )
    rows = []
    for name, label in (
        ("auto", "`svd_solver='auto'`"),
        ("covariance_eigh", "`'covariance_eigh'`"),
    ):
        ratio = median(times["ours"]) / median(times[name])
        rows.append(
            [
                f"rwPCA fit vs scikit-learn PCA {label} of D Phi",
                f"{median(times['ours']):.3f} s",
                f"{median(times[name]):.3f} s",
                f"{ratio:.2f}",
                "<= 1",
                yes_no(ratio <= 1),
            ]
        )
    auto_solver = getattr(fitted["auto"], "_fit_svd_solver", "?")
    products = covariance_products(phi, repeats)
    body = [
        f"`ReturnWeightedPCA(explained_variance=0.99).fit(phi, d)` on the {phi.shape[0]:,} x "
        f"{phi.shape[1]} float32 pixels of a batch with the REPS weights d of item 3 (float64 "
        "inside) against `sklearn.decomposition.PCA(n_components=0.99)` on the weighted rows "
        "D Phi (the same eigenproblem; forming D Phi in float64 is inside its timing), one "
        f"BLAS thread, median of {repeats} fits. scikit-learn's `auto` chose "
        f"`{auto_solver}`. Same dimension: {same_n} ({reducer.n_components} vs "
        f"{reference.n_components_}); largest explained-variance-ratio gap {ratio_gap:.1e}.",
        "",
        *table(["item", "measured", "baseline", "ratio", "target", "met?"], rows),
        "",
        "Where the gap comes from: the fit is mostly the float64 product Phi_c^T Phi_c of the "
        "centred rows, and the two libraries' BLAS differ. The product alone, same matrix, one "
        f"thread, median of {repeats}:",
        "",
        *table(
            [f"X^T X, X = {phi.shape[0]:,} x {phi.shape[1]} float64", "s (median)"],
            [[name, f"{median(t):.3f}"] for name, t in products.items()],
        ),
    ]
    ratio = median(times["ours"]) / min(median(times["auto"]), median(times["covariance_eigh"]))
    return Section(
        "4. rwPCA fit vs scikit-learn's PCA",
        body,
        f"rwPCA {median(times['ours']):.3f} s vs scikit-learn {median(times['auto']):.3f} s (auto)"
        f" / {median(times['covariance_eigh']):.3f} s (covariance_eigh)",
        {"ratio": ratio},
    )


# ------------------------------------------------------------------------- 5. batched env
def item_env(sizes: Sizes, repeats: int) -> Section:
    from envs.bench import gymnasium_rate, torchrl_rate

    rows, ratios = [], {}
    for batch in sizes.env_batches:
        ours = torchrl_rate(batch, sizes.env_seconds, repeats)
        theirs = gymnasium_rate(batch, sizes.env_seconds, repeats)
        ratios[batch] = ours / theirs
        target = ">= 20x" if batch == max(sizes.env_batches) else "-"
        met = yes_no(ours / theirs >= 20) if batch == max(sizes.env_batches) else ""
        rows.append(
            [
                f"B = {batch}: PixelWorldEnv (TorchRL) vs SyncVectorEnv (Gymnasium), steps/s",
                f"{ours:,.0f}",
                f"{theirs:,.0f}",
                f"{ours / theirs:.1f}x",
                target,
                met,
            ]
        )
    body = [
        "Random in-box actions, finished rows reset, a step is one env transition (a vector "
        f"step of B envs counts B); median of {repeats} windows of {sizes.env_seconds:g} s per "
        "cell (`envs.bench`, also `make bench-env`).",
        "",
        *table(["item", "measured", "baseline", "ratio", "target", "met?"], rows),
    ]
    largest = max(sizes.env_batches)
    return Section(
        "5. Batched pixelworld vs Gymnasium's SyncVectorEnv",
        body,
        ", ".join(f"B={b}: {r:.1f}x" for b, r in ratios.items()),
        {"ratio": ratios[largest]},
    )


# ---------------------------------------------------------------------------- 6. the sweep
@dataclass
class TrialCost:
    """Seconds of one method's trial, from a short run's metrics.csv and summary.json."""

    setup: float  # before the first iteration (env, reducer pretraining, ...)
    first: float  # iteration 1 (no evaluation)
    typical: float  # median of the later iterations without evaluation
    evaluation: float  # what an evaluation adds to its iteration

    def projected(self, iterations: int, eval_every: int) -> float:
        evaluations = iterations // eval_every + (iterations % eval_every != 0)
        return (
            self.setup
            + self.first
            + (iterations - 1) * self.typical
            + evaluations * self.evaluation
        )


def measure_trial(sizes: Sizes, method: str, folder: Path) -> TrialCost:
    """Run ``method`` for ``trial_iterations`` iterations, evaluating only in the last."""
    k = sizes.trial_iterations
    cfg = pixelworld_config(sizes, f"+method={method}", f"iterations={k}", f"eval.every={k}")
    folder.mkdir(parents=True, exist_ok=True)
    summary = run(cfg, folder)
    with open(folder / "metrics.csv") as file:
        seconds = [float(row["seconds"]) for row in csv.DictReader(file)]
    later = seconds[1:-1] or seconds[:1]
    typical = median(later)
    return TrialCost(
        setup=max(summary["wall_seconds"] - sum(seconds), 0.0),
        first=seconds[0],
        typical=typical,
        evaluation=max(seconds[-1] - typical, 0.0) if k > 1 else 0.0,
    )


@dataclass
class RecordedTrials:
    """Finished sweep runs of one method under ``outputs/reproduce/pixelworld`` (not in git)."""

    seconds: float  # mean wall seconds, scaled linearly to the protocol's iterations
    runs: int
    iterations: int  # what they ran
    early: float  # median seconds of iterations 2-3 (as measured here)
    late: float  # median seconds of the iterations in the second half, evaluations aside


# Sweeps whose finished runs item 6 reports, newest code first: the full-protocol sweep of
# docs/results/commands/run_fig4_full.sh (this code), then the reduced one of the code before.
RECORDED_SWEEPS = {
    "outputs/reproduce/pixelworld_full": "this code (issue 6 speed-ups)",
    "outputs/reproduce/pixelworld": "the code before the issue 6 speed-ups",
}


def recorded_sweep() -> tuple[Path, str] | None:
    """The first sweep folder of :data:`RECORDED_SWEEPS` with a finished run, and its label."""
    for folder, label in RECORDED_SWEEPS.items():
        if any((ROOT / folder).glob("*/seed=*/summary.json")):
            return ROOT / folder, label
    return None


def recorded_trials(
    iterations: int, eval_every: int, folder: Path | None
) -> dict[str, RecordedTrials]:
    found: dict[str, list[tuple[float, int, list[float]]]] = {}
    paths = sorted(folder.glob("*/seed=*/summary.json")) if folder is not None else []
    for path in paths:
        try:
            summary = json.loads(path.read_text())
            with open(path.parent / "metrics.csv") as file:
                seconds = [float(row["seconds"]) for row in csv.DictReader(file)]
        except (OSError, ValueError, KeyError):
            continue
        method = path.parent.parent.name
        if method in METHODS and summary.get("iterations") and summary.get("wall_seconds"):
            found.setdefault(method, []).append(
                (summary["wall_seconds"], summary["iterations"], seconds)
            )
    recorded = {}
    for method, runs in found.items():
        plain = [  # iterations without an evaluation: (iteration, seconds)
            (i, t) for _, _, seconds in runs for i, t in enumerate(seconds, 1) if i % eval_every
        ]
        half = max(it for _, it, _ in runs) // 2
        recorded[method] = RecordedTrials(
            seconds=statistics.mean(s * iterations / it for s, it, _ in runs),
            runs=len(runs),
            iterations=max(it for _, it, _ in runs),
            early=median([t for i, t in plain if i in (2, 3)] or [math.nan]),
            late=median([t for i, t in plain if i > half] or [math.nan]),
        )
    return recorded


def item_sweep(sizes: Sizes) -> Section:
    iterations, every = sizes.sweep_iterations, sizes.sweep_eval_every
    costs: dict[str, TrialCost] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for method in METHODS:
            costs[method] = measure_trial(sizes, method, Path(tmp) / method)
            cost = costs[method]
            print(
                f"  [6] {method}: setup {cost.setup:.1f} s, iteration 1 {cost.first:.2f} s, "
                f"typical {cost.typical:.2f} s, evaluation {cost.evaluation:.2f} s",
                flush=True,
            )
    sweep = recorded_sweep()
    recorded = recorded_trials(iterations, every, sweep[0] if sweep else None)
    rows = []
    for method, cost in costs.items():
        seen = recorded.get(method)
        rows.append(
            [
                method,
                f"{cost.setup:.1f}",
                f"{cost.first:.2f}",
                f"{cost.typical:.2f}",
                f"{cost.evaluation:.2f}",
                f"{cost.projected(iterations, every):.0f}",
                f"{seen.seconds:.0f} ({seen.runs} runs of {seen.iterations} it.)" if seen else "-",
                f"{seen.early:.1f} / {seen.late:.1f}" if seen else "-",
            ]
        )
    per_seed = sum(cost.projected(iterations, every) for cost in costs.values())
    sweep_hours = per_seed * sizes.sweep_seeds / sizes.sweep_jobs / 3600
    recorded_hours = None
    if set(recorded) == set(METHODS):  # the recorded runs already shared the cores
        recorded_seed = sum(trial.seconds for trial in recorded.values())
        recorded_hours = recorded_seed * sizes.sweep_seeds / sizes.sweep_jobs / 3600
    body = [
        f"Each method ran {sizes.trial_iterations} iterations of the default config "
        f"({sizes.episodes} episodes x {sizes.horizon} steps; evaluation of "
        f"{sizes.eval_episodes} episodes in the last iteration only) through `rwdr.train.run`, "
        "in this process. From its metrics.csv (seconds per iteration) and summary.json (wall "
        "time): setup = wall time before iteration 1 (pre_pca's pretraining is here), iteration 1"
        " (rwPCA, PCA and CMI still on the identity reducer), a typical iteration = median of "
        "the iterations between the first and the last, evaluation = the last iteration minus "
        f"a typical one. A {iterations}-iteration trial with evaluation every {every} iterations "
        f"= setup + iteration 1 + {iterations - 1} typical + {iterations // every} evaluations. "
        "**This is a lower bound for the REPS methods on raw or selected features**: their "
        "dual gets harder as the weights concentrate (compare the recorded iterations 2-3 "
        "with the second half of the recorded runs below), while rwPCA/PCA iterations get "
        "cheaper as the dimension falls. The sweep = 6 methods x "
        f"{sizes.sweep_seeds} seeds at {sizes.sweep_jobs} jobs in parallel (one per core, "
        "as `make reproduce-pixelworld` runs), assuming each job as fast as it is alone.",
        "",
        *table(
            [
                "method",
                "setup (s)",
                "iteration 1 (s)",
                "typical iteration (s)",
                "evaluation (s)",
                f"projected trial, {iterations} it. (s, lower bound)",
                f"recorded sweep runs, scaled to {iterations} it. (s)",
                "recorded: iterations 2-3 / second half (s)",
            ],
            rows,
        ),
        "",
        (
            f"Recorded = mean `wall_seconds` of the finished runs under "
            f"`{sweep[0].relative_to(ROOT)}` on this machine, scaled linearly to the "
            f"protocol's iterations; they ran with {sweep[1]}, two jobs sharing the cores."
            if sweep
            else "Recorded: no finished sweep runs on this machine."
        ),
        "",
        *table(
            ["item", "measured", "baseline", "ratio", "target", "met?"],
            [
                [
                    f"whole Fig. 4 sweep (6 methods x {sizes.sweep_seeds} seeds x {iterations} "
                    f"it., {sizes.sweep_jobs} cores)",
                    f"{sweep_hours:.2f} h (projected lower bound)"
                    + (
                        f"; {recorded_hours:.1f} h from the recorded runs"
                        if recorded_hours is not None
                        else ""
                    ),
                    "-",
                    "-",
                    "<= 1 h",
                    yes_no(sweep_hours <= 1),
                ]
            ],
        ),
    ]
    slowest = max(costs, key=lambda m: costs[m].projected(iterations, every))
    return Section(
        "6. One trial per method, and the whole Fig. 4 sweep",
        body,
        f"sweep {sweep_hours:.2f} h projected; slowest trial {slowest} "
        f"{costs[slowest].projected(iterations, every):.0f} s",
        {"hours": sweep_hours},
    )


# --------------------------------------------------------------------------- 7. peak memory
def peak_rss_of_run(sizes: Sizes, method: str, folder: Path) -> float:
    """Peak resident memory (GB) of ``python -m rwdr.train`` run in a child process."""
    k = sizes.memory_iterations
    overrides = [
        f"+method={method}",
        *task_overrides(sizes),
        *sizes.trial_overrides,
        f"iterations={k}",
        f"eval.every={k}",
        "log.tensorboard=false",
        "log.progress=false",
        f"hydra.run.dir={folder}",
    ]
    probe = (
        "import resource, subprocess, sys; "
        "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe, sys.executable, "-m", "rwdr.train", *overrides],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "RL_LOGGING_LEVEL": "WARNING"},
        check=True,
    )
    return int(out.stdout.split()[-1]) / 1024**2  # ru_maxrss is in KiB on Linux


def ddpg_transition_bytes(sizes: Sizes) -> int:
    """Bytes one transition takes in the storage of the run's own DDPG replay buffer, in the
    dtypes it holds: the buffer of ``run_ddpg`` (its ``compact_observations`` decision) extended
    with a short real pixelworld rollout."""
    from rwdr.baselines.ddpg import (
        TRANSITION_KEYS,
        bytes_per_transition,
        compacts_observations,
        make_replay_buffer,
    )

    cfg = pixelworld_config(sizes, "+method=ddpg")
    cpu = torch.device("cpu")
    env = make_task(cfg.task, cpu).make_env(1, 0)
    transitions = env.rollout(8).reshape(-1).select(*TRANSITION_KEYS)
    compact = compacts_observations(cfg.baseline, cfg.task, env.observation_spec["observation"])
    buffer = make_replay_buffer(cfg.baseline, transitions.numel(), cpu, 0, compact)
    buffer.extend(transitions)
    return bytes_per_transition(buffer)


def ddpg_buffer_gb(sizes: Sizes, transition_bytes: int | None = None) -> float:
    """Bytes the DDPG replay storage fills over the protocol (min(buffer, all transitions)), from
    ``transition_bytes`` (default: :func:`ddpg_transition_bytes`), in GiB."""
    if transition_bytes is None:
        transition_bytes = ddpg_transition_bytes(sizes)
    cfg = pixelworld_config(sizes, "+method=ddpg")
    capacity = min(
        cfg.baseline.buffer_size, sizes.sweep_iterations * sizes.episodes * sizes.horizon
    )
    return capacity * transition_bytes / 1024**3


def item_memory(sizes: Sizes) -> Section:
    rows = []
    peaks = {}
    with tempfile.TemporaryDirectory() as tmp:
        for method in sizes.memory_runs:
            peaks[method] = peak_rss_of_run(sizes, method, Path(tmp) / method)
            rows.append(
                [
                    f"`python -m rwdr.train +method={method}` ({sizes.memory_iterations} it., "
                    "one evaluation), peak RSS",
                    f"{peaks[method]:.2f} GB",
                    "-",
                    "-",
                    f"<= {sizes.memory_limit_gb:g} GB",
                    yes_no(peaks[method] <= sizes.memory_limit_gb),
                ]
            )
    per_transition = ddpg_transition_bytes(sizes)
    buffer = ddpg_buffer_gb(sizes, per_transition)
    rows.append(
        [
            f"DDPG replay storage after {sizes.sweep_iterations} iterations ({per_transition} "
            "bytes a transition; computed, not measured)",
            f"{buffer:.2f} GB",
            "-",
            "-",
            f"<= {sizes.memory_limit_gb:g} GB",
            yes_no(buffer <= sizes.memory_limit_gb),
        ]
    )
    body = [
        "Peak resident set size of whole training processes (`ru_maxrss` of the child), "
        f"{sizes.episodes} x {sizes.horizon} batches and a {sizes.eval_episodes}-episode "
        "evaluation. rwPCA's peak does not grow with the iterations (each batch replaces the "
        "last); pre_pca streams its pretraining samples (`reducer.pretrain_samples`, 500,000 x "
        "441) into one covariance, a collected batch at a time, at the start. DDPG's replay "
        "storage (1e6 transitions, Lillicrap et al.) fills as the run goes, so a short run "
        "does not show it: its size is the bytes a transition takes in a real buffer (the "
        "run's own, extended with a short rollout) times the transitions it ends up holding. "
        "Without pixel noise the storage keeps observation and next observation as int8 "
        "image codes (`baseline.compact_observations=auto`, every write checked to round-trip "
        "exactly; sampling casts back to the same float32), 441 bytes each instead of 1,764.",
        "",
        *table(["item", "measured", "baseline", "ratio", "target", "met?"], rows),
    ]
    return Section(
        "7. Peak memory of a pixelworld run",
        body,
        ", ".join(f"{m} {gb:.2f} GB" for m, gb in peaks.items()) + f", DDPG buffer {buffer:.2f} GB",
        {"peaks": peaks},
    )


# ----------------------------------------------------------------------------------- report
def machine_lines(args, sizes: Sizes) -> list[str]:
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    command = "python -m rwdr.bench " + " ".join(sys.argv[1:]) if sys.argv[1:] else "make bench"
    return [
        f"- Measured {datetime.date.today().isoformat()} with `{command}` "
        f"({'quick smoke sizes: the numbers mean nothing' if args.quick else 'full sizes'}, "
        f"{args.repeats} repeats per side).",
        f"- Machine: {model}, {os.cpu_count()} cores, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}.",
        f"- torch {torch.__version__}, torchrl {torchrl.__version__}, "
        f"{torch.get_num_threads()} torch thread (one per sweep job), device cpu.",
        "- The machine is shared: other jobs may run beside the bench. Each comparison runs "
        "its sides in turn in this one process and reports medians; read the ratios, not "
        f"single times. Load average (1 min) at the start: {args.load[0]:.2f}, at the end: "
        f"{os.getloadavg()[0]:.2f}; training and sweep-worker processes beside it at the start: "
        f"{args.load[1]}.",
        "- **GPU: the `device=cuda` path is unverified on a GPU machine** (none was available "
        "here); every figure below is CPU.",
    ]


def other_training_processes() -> int:
    """How many ``rwdr.train`` processes and sweep workers (joblib) run beside the bench."""
    count = 0
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        with contextlib.suppress(OSError):
            text = cmdline.read_bytes()
            if (b"rwdr.train" in text or b"loky" in text) and cmdline.parent.name != str(
                os.getpid()
            ):
                count += 1
    return count


def summary_table(sections: list[Section]) -> list[str]:
    rows = [[section.title, section.summary] for section in sections]
    return table(["item", "result"], rows)


def render(args, sizes: Sizes, sections: list[Section]) -> str:
    lines = [
        "# Benchmarks",
        "",
        "How fast rwdr runs the experiments of Parisi et al. (IROS 2017) on this machine "
        "(issue 6). Made by `make bench` (`python -m rwdr.bench`); `python -m rwdr.bench "
        "--quick` is the smoke run the tests use.",
        "",
        *machine_lines(args, sizes),
        "",
        *summary_table(sections),
    ]
    for section in sections:
        lines += ["", f"## {section.title}", "", *section.body]
    return "\n".join(lines) + "\n"


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke run")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats per side")
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "benchmarks.md")
    parser.add_argument(
        "--items", type=str, default="1,2,3,4,5,6,7", help="comma-separated items to run"
    )
    args = parser.parse_args(argv)
    sizes = QUICK if args.quick else FULL
    args.repeats = args.repeats or (1 if args.quick else 5)
    items = {int(i) for i in args.items.split(",")}
    args.load = (os.getloadavg()[0], other_training_processes())
    torch.set_num_threads(1)
    start = time.perf_counter()
    cfg = pixelworld_config(sizes)
    sections: list[Section] = []

    def progress(section: Section) -> None:
        sections.append(section)
        item, elapsed = section.title.split(".")[0], time.perf_counter() - start
        print(f"[{item}] {section.summary} ({elapsed:.0f} s)", flush=True)

    samples = episode_batch(initial_batch(sizes), SUCCESS_KEYS).samples
    if 1 in items:
        progress(item_collection(sizes, args.repeats))
    if 2 in items:
        progress(item_iteration(sizes, args.repeats))
    weights = torch.ones(samples.numel(), dtype=torch.float64)
    if 3 in items:
        section, weights = item_dual(samples, cfg, sizes, args.repeats)
        progress(section)
    if 4 in items:
        progress(item_rwpca(samples, weights, args.repeats))
    if 5 in items:
        progress(item_env(sizes, args.repeats))
    if 6 in items:
        progress(item_sweep(sizes))
    if 7 in items:
        progress(item_memory(sizes))
    report = render(args, sizes, sections)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(report)
    print(f"wrote {args.output}", flush=True)
    return report


if __name__ == "__main__":
    main()
