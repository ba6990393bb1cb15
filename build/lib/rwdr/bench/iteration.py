"""Item 2: one pixelworld iteration, phase by phase."""

from __future__ import annotations

import time

import torch

from rwdr.bench.common import Section, Sizes, median, pixelworld_config, table, yes_no
from rwdr.builders import (
    EVAL_SEED_OFFSET,
    algorithm_options,
    build_reducer,
    make_collector,
    make_head,
    make_stepper,
)
from rwdr.evaluate import evaluate
from rwdr.objectives import (
    make_algorithm,
)
from rwdr.policies import make_policy
from rwdr.tasks import make_task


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
    stepper = make_stepper(cfg, task, algorithm, reducer, head)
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
