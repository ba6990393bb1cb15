"""The Fig. 4 sweep's wall-time ledger (experiments/sweep_attempts.py): a killed
attempt is closed at the sweep's last write before the next start, and timing.json adds up
every attempt."""

import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).parents[1] / "experiments" / "sweep_attempts.py"
_spec = importlib.util.spec_from_file_location("sweep_attempts", _PATH)
sweep_attempts = sys.modules[_spec.name] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sweep_attempts)


def _touch(path: Path, mtime: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("x")
    os.utime(path, (mtime, mtime))


def test_a_killed_attempt_ends_at_the_last_write_and_the_attempts_add_up(tmp_path, monkeypatch):
    ledger, sweep = tmp_path / "out" / "attempts.json", tmp_path / "sweep"
    clock = iter([1000.0, 5000.0, 5600.0])
    monkeypatch.setattr(sweep_attempts, "_now", lambda: next(clock))
    sweep_attempts.start(ledger, sweep)  # t = 1000, then killed
    _touch(sweep / "none" / "seeds=0-19" / "seed=0" / "metrics.csv", 1900.0)
    _touch(sweep / "none" / "seeds=0-19" / "seed=1" / "summary.json", 1800.0)
    sweep_attempts.start(ledger, sweep)  # t = 5000: the first attempt ends at 1900
    sweep_attempts.paused(ledger, 100.0)  # stopped while something else was measured
    sweep_attempts.finish(ledger, sweep, 0)  # t = 5600

    attempts = json.loads(ledger.read_text())
    assert [(a["start"], a["end"]) for a in attempts] == [(1000.0, 1900.0), (5000.0, 5600.0)]
    assert attempts[0]["end_reconstructed"] and "end_reconstructed" not in attempts[1]
    timing = json.loads((tmp_path / "out" / "timing.json").read_text())
    assert timing["attempts"] == [900.0, 500.0] and timing["seconds"] == 1400.0
    assert timing["paused_seconds"] == 100.0
    assert timing["resumed"] and timing["partial"] and timing["finished_trials"] == 1


def test_finish_without_a_start_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="no attempt under way"):
        sweep_attempts.finish(tmp_path / "attempts.json", tmp_path, 0)


def test_close_ends_a_copied_ledger_at_the_sweeps_last_write(tmp_path, monkeypatch):
    ledger, sweep = tmp_path / "attempts.json", tmp_path / "sweep"
    clock = iter([1000.0, 9000.0])
    monkeypatch.setattr(sweep_attempts, "_now", lambda: next(clock))
    sweep_attempts.start(ledger, sweep)
    _touch(sweep / "ddpg" / "seeds=0-4" / "seed=0" / "metrics.csv", 4000.0)
    sweep_attempts.close(ledger, sweep)  # at t = 9000, the sweep last wrote at 4000
    assert json.loads(ledger.read_text())[0]["end"] == 4000.0
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert timing["seconds"] == 3000.0 and timing["partial"] and not timing["resumed"]
    with pytest.raises(SystemExit, match="no attempt under way"):
        sweep_attempts.close(ledger, sweep)
