"""Seconds per CMISelector.fit on a pixelworld batch: this checkout against a baseline commit.

    .venv/bin/python experiments/bench_cmi.py [--repeats 5] [--baseline REV]

The batch is the last reducer fit of a short pixelworld training with ``+method=cmi``
(``--iterations``, default 1: the first batch, the largest, of the initial controller; its
features, weights and returns, and the k the run kept), captured once into ``--fixture``
(default /tmp/cmi_fixture.pt) and reused. The baseline's rwdr/reducers/cmi.py
(default: the commit before the faster selection) is loaded from git as a module of
its own, next to this checkout's. Both fit the same batch in turn, ``--repeats`` times each,
on one torch thread; the script prints the median wall and CPU seconds per fit of each and
whether they selected the same features in the same order.
"""

from __future__ import annotations

import argparse
import runpy
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
BEFORE_ISSUE_16 = "cd949b94d57752a82955da2eb3cccd0923892ada"


def capture_fixture(path: Path, iterations: int) -> None:
    """Run a short pixelworld cmi training, keeping the arguments of its last reducer fit."""
    import rwdr.reducers.cmi as cmi

    fit, captured = cmi.CMISelector.fit, {}

    def capturing_fit(self, features, weights=None, returns=None):
        out = fit(self, features, weights, returns=returns)
        captured.update(features=features.clone(), weights=weights.clone(), k=out.n_components)
        captured["returns"] = None if returns is None else returns.clone()
        return out

    cmi.CMISelector.fit = capturing_fit
    with tempfile.TemporaryDirectory() as run_dir:
        sys.argv = [
            "rwdr.train",
            "task=pixelworld",
            "+method=cmi",
            f"iterations={iterations}",
            "eval.at_start=false",
            "eval.every=1000",
            "eval.episodes=10",
            "log.tensorboard=false",
            "log.progress=false",
            f"hydra.run.dir={run_dir}",
        ]
        try:
            runpy.run_module("rwdr.train", run_name="__main__")
        except SystemExit as exit_:
            if exit_.code not in (None, 0):
                raise
    cmi.CMISelector.fit = fit
    torch.save(captured, path)


def baseline_module(revision: str) -> types.ModuleType:
    source = subprocess.run(
        ["git", "show", f"{revision}:rwdr/reducers/cmi.py"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    module = types.ModuleType("cmi_baseline")
    sys.modules[module.__name__] = module
    exec(compile(source, f"{revision}:rwdr/reducers/cmi.py", "exec"), module.__dict__)
    return module


def timed_fit(selector_class, batch) -> tuple[float, float, list[int]]:
    wall, cpu = time.perf_counter(), time.process_time()
    selector = selector_class(k=batch["k"])
    selector.fit(batch["features"], batch["weights"], returns=batch["returns"])
    return time.perf_counter() - wall, time.process_time() - cpu, selector.selected.tolist()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fixture", type=Path, default=Path("/tmp/cmi_fixture.pt"))
    parser.add_argument("--iterations", type=int, default=1, help="of the capturing run")
    parser.add_argument("--baseline", default=BEFORE_ISSUE_16, help="git revision")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if not args.fixture.exists():
        capture_fixture(args.fixture, args.iterations)
    batch = torch.load(args.fixture)
    from rwdr.reducers.cmi import CMISelector

    sides = {"baseline": baseline_module(args.baseline).CMISelector, "this checkout": CMISelector}
    torch.set_num_threads(1)
    times = {name: [] for name in sides}
    selections = {}
    for _ in range(args.repeats):  # in turn, so that load beside us hits both sides alike
        for name, selector_class in sides.items():
            wall, cpu, selections[name] = timed_fit(selector_class, batch)
            times[name].append((wall, cpu))
    n, m = batch["features"].shape
    print(f"fixture {args.fixture}: N={n} samples, m={m} features, k={batch['k']}")
    print(f"{'side':14s} {'wall s/fit':>10s} {'cpu s/fit':>10s}  (medians of {args.repeats})")
    for name, pairs in times.items():
        wall, cpu = (statistics.median(column) for column in zip(*pairs, strict=True))
        print(f"{name:14s} {wall:10.3f} {cpu:10.3f}")
    same = selections["baseline"] == selections["this checkout"]
    print(f"same selection, same order: {'yes' if same else 'NO'}")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
