"""Per-job overhead of each multirun launcher: wall and CPU seconds per job of a sweep whose jobs
are all finished already (skip_finished=true), so that a job is start-up and nothing else.

    .venv/bin/python experiments/launcher_overhead.py [--jobs 8] [--repeats 2]

For each launcher, the sweep of JOBS skipped jobs minus the sweep of one, divided by JOBS - 1
(the sweep's own start-up cancels out); every launcher runs one job at a time. "subprocess" is
a fresh ``python -m rwdr.train`` per job (a launcher that execs each job), measured directly.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = "task=lqr task.episodes=3 task.horizon=10 iterations=1 eval.episodes=3".split()
TINY += ["log.progress=false", "log.tensorboard=false"]
LAUNCHERS = {
    "basic (Hydra's, in-process)": ["hydra/launcher=basic"],
    "serial (rwdr, a fork per job)": ["hydra/launcher=serial"],
    "parallel (rwdr, a fork per job)": ["hydra/launcher=parallel", "hydra.launcher.n_jobs=1"],
    "joblib (loky workers)": ["hydra/launcher=joblib", "hydra.launcher.n_jobs=1"],
    "local (submitit; starts every job at once)": ["hydra/launcher=local"],
}


def timed(command: list[str]) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the command and its children)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    env = {**os.environ, "RL_LOGGING_LEVEL": "WARNING"}
    subprocess.run(command, cwd=ROOT, env=env, check=True, capture_output=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def sweep(folder: Path, jobs: int, launcher: list[str]) -> list[str]:
    return [
        sys.executable,
        "-m",
        "rwdr.train",
        "-m",
        *TINY,
        f"seed=range(0,{jobs})",
        "skip_finished=true",
        f"hydra.sweep.dir={folder}",
        'hydra.sweep.subdir="seed=${seed}"',
        *launcher,
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        timed(sweep(folder, args.jobs, LAUNCHERS["serial (rwdr, a fork per job)"]))  # finished
        print(f"| launcher | wall s / job | CPU s / job |  ({args.jobs} skipped jobs)")
        print("|---|---|---|")
        for name, launcher in LAUNCHERS.items():
            best = None
            for _ in range(args.repeats):
                many = timed(sweep(folder, args.jobs, launcher))
                one = timed(sweep(folder, 1, launcher))
                per_job = tuple((m - o) / (args.jobs - 1) for m, o in zip(many, one, strict=True))
                best = per_job if best is None else min(best, per_job)
            print(f"| {name} | {best[0]:.2f} | {best[1]:.2f} |")
        single = ["rwdr.train", *TINY, "skip_finished=true", f'hydra.run.dir="{folder}/seed=0"']
        best = min(timed([sys.executable, "-m", *single]) for _ in range(args.repeats))
        print(f"| subprocess (a fresh interpreter per job) | {best[0]:.2f} | {best[1]:.2f} |")


if __name__ == "__main__":
    main()
