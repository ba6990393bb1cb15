"""Sweeps: the submitit_local preset runs jobs, and finished runs are skipped on a rerun."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.cli import rwdr_train_in_process

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "task=lqr",
    "task.episodes=3",
    "task.horizon=10",
    "iterations=2",
    "eval.episodes=3",
    "log.progress=false",
    "log.tensorboard=false",
]


def multirun(*overrides):
    env = {**os.environ, "RL_LOGGING_LEVEL": "WARNING"}
    return subprocess.run(
        [sys.executable, "-m", "rwdr.train", "-m", *TINY, *overrides],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=600,
    )


def test_two_job_sweep_through_submitit_local_then_skipped_on_rerun(tmp_path):
    layout = ["seed=0,1", f"hydra.sweep.dir={tmp_path}", 'hydra.sweep.subdir="seed=${seed}"']
    first = multirun("hydra/launcher=local", *layout, "skip_finished=true")
    assert first.returncode == 0, first.stderr[-2000:]
    for seed in (0, 1):
        summary = json.loads((tmp_path / f"seed={seed}" / "summary.json").read_text())
        assert summary["iterations"] == 2 and summary["config"]["seed"] == seed
    assert list(tmp_path.glob(".submitit/*/*_log.out"))  # the jobs ran through submitit

    (tmp_path / "seed=1" / "summary.json").unlink()  # as if seed 1 had been killed
    before = (tmp_path / "seed=0" / "metrics.csv").read_text()
    again = multirun(*layout, "skip_finished=true")
    assert again.returncode == 0, again.stderr[-2000:]
    assert "seed=0 is finished (summary.json exists): skipped" in again.stdout
    assert (tmp_path / "seed=0" / "metrics.csv").read_text() == before
    assert (tmp_path / "seed=1" / "summary.json").exists()
    assert list((tmp_path / "seed=1").glob("metrics.*.csv.bak"))  # the killed attempt is kept


@pytest.mark.parametrize(
    "swept",
    [["reducer=pca,rwpca"], ["+method=pca,rwpca"]],
    ids=["reducer-swept", "method-preset"],
)
def test_report_groups_a_plain_multirun_by_its_swept_override(tmp_path, swept):
    """The README's multirun with the default sub-folders: one row per swept value, every run
    finished, no folder or config problem."""
    from rwdr.report import build_report

    code, stderr = rwdr_train_in_process(
        "-m", *TINY, *swept, "seed=0,1", f"hydra.sweep.dir={tmp_path}"
    )
    assert code == 0, stderr[-2000:]
    key = swept[0].split("=")[0].lstrip("+")
    folders = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.glob("*/seed=*"))
    assert len(folders) == 4 and all(f"{key}=" in f for f in folders), folders
    build_report(tmp_path, out=tmp_path / "report")
    table = (tmp_path / "report" / "table.md").read_text()
    rows = [
        line
        for line in table.splitlines()
        if line.startswith("| pca") or line.startswith("| rwpca")
    ]
    assert [row.split("|")[1].strip() for row in rows] == ["pca", "rwpca"], table
    assert all(row.split("|")[2].strip() == "2" for row in rows), table  # both seeds finished
    assert table.rstrip().endswith("none"), table  # "Failed, incomplete and missing runs: none"
