"""Running ``python -m rwdr.train`` from tests, and reading what a run wrote."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import sys
from pathlib import Path

from tests.support import zygote

ROOT = Path(__file__).resolve().parents[2]
# A pixelworld run that takes a second or two with any reducer (pre_pca pretrains on one batch
# of samples, kpca's landmarks are the batch's 120 samples).
TINY_PIXELWORLD = [
    "task.episodes=4",
    "task.horizon=30",
    "iterations=2",
    "eval.every=1",
    "eval.episodes=6",
    "log.progress=false",
]


def train_command(*overrides) -> list[str]:
    return [sys.executable, "-m", "rwdr.train", *overrides]


def train_environment(env=None) -> dict:
    return {**os.environ, "RL_LOGGING_LEVEL": "WARNING", **(env or {})}


def rwdr_train(*overrides, check=True, env=None):
    """``python -m rwdr.train`` in a separate process, forked from the worker's pre-imported
    zygote (tests/support/zygote.py: what a separate process keeps and what it does not)."""
    result = zygote.run(
        train_command(*overrides),
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=train_environment(env),
        timeout=600,
    )
    if check:
        assert result.returncode == 0, result.stderr[-3000:]
    return result


def read_metrics(folder: Path, include_start: bool = False) -> list[dict]:
    """metrics.csv's rows; row 0 (the start controller's evaluation) only with include_start."""
    with open(folder / "metrics.csv") as file:
        rows = list(csv.DictReader(file))
    return rows if include_start else [row for row in rows if row["iteration"] != "0"]


def rwdr_train_in_process(*overrides) -> tuple[int | None, str]:
    """``python -m rwdr.train`` in this interpreter: (exit status, stderr). For invocations that
    stop at start (config errors): one fresh interpreter each cost ~8 s, this ~0.3 s."""
    import rwdr.train

    argv, stderr, code = sys.argv, io.StringIO(), 0
    sys.argv = [rwdr.train.__file__, *overrides]
    try:
        with contextlib.redirect_stderr(stderr):
            rwdr.train.cli()
    except SystemExit as exit_:
        code = exit_.code
    finally:
        sys.argv = argv
    return code, stderr.getvalue()
