"""The wall-time ledger of a resumable sweep that may span sessions (the Fig. 4 run in lockstep).

    python sweep_attempts.py start  LEDGER SWEEP          # before the sweep starts
    python sweep_attempts.py finish LEDGER SWEEP STATUS   # after it ends; writes timing.json
    python sweep_attempts.py paused LEDGER SECONDS        # the sweep was stopped (SIGSTOP) a while
    python sweep_attempts.py close  LEDGER SWEEP          # timing.json of a copy, at its last write

LEDGER (a JSON list) gets one entry an attempt: its start, its end and the commit it ran. An
attempt that was killed with its session has no end; the next ``start`` closes it at the last
time any file under SWEEP was written before the new start, and marks the end reconstructed.
``finish`` writes ``timing.json`` beside the ledger: the sum of all attempts' wall seconds, how
many of the 120 trials finished, and whether the measurement is partial or resumed. ``close``
ends the open attempt at the sweep's last write and writes timing.json: for a copy of the
ledger and the sweep taken while (or after) the sweep ran elsewhere. Seconds
the sweep was paused (its jobs stopped with SIGSTOP while something else was measured on the
same cores) are left out of its attempt.
"""

from __future__ import annotations

import datetime
import json
import subprocess
import sys
import time
from pathlib import Path

TRIALS = 120  # 6 methods x 20 seeds


def _now() -> float:
    return time.time()


def _load(ledger: Path) -> list[dict]:
    return json.loads(ledger.read_text()) if ledger.exists() else []


def _save(ledger: Path, attempts: list[dict]) -> None:
    ledger.parent.mkdir(parents=True, exist_ok=True)
    tmp = ledger.with_suffix(".tmp")
    tmp.write_text(json.dumps(attempts, indent=2) + "\n")
    tmp.replace(ledger)


def _last_write(sweep: Path, before: float) -> float | None:
    times = [p.stat().st_mtime for p in sweep.rglob("*") if p.is_file()]
    times = [t for t in times if t < before]
    return max(times) if times else None


def _commit() -> str:
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip()


def _end_at_last_write(attempt: dict, sweep: Path, before: float) -> None:
    """Close an attempt that has no end at the sweep's last write before ``before``."""
    end = _last_write(sweep, before)
    attempt["end"] = max(end, attempt["start"]) if end else attempt["start"]
    attempt["end_reconstructed"] = True


def _under_way(ledger: Path) -> list[dict]:
    """The ledger's attempts, the last of them still open (or exit naming the ledger)."""
    attempts = _load(ledger)
    if not attempts or attempts[-1].get("end") is not None:
        sys.exit(f"{ledger}: no attempt under way (run `start` first)")
    return attempts


def start(ledger: Path, sweep: Path) -> None:
    attempts, now = _load(ledger), _now()
    for attempt in attempts:
        if attempt.get("end") is None:
            _end_at_last_write(attempt, sweep, now)
    attempts.append({"start": now, "end": None, "commit": _commit()})
    _save(ledger, attempts)


def paused(ledger: Path, seconds: float) -> None:
    attempts = _under_way(ledger)
    attempts[-1]["paused_seconds"] = attempts[-1].get("paused_seconds", 0.0) + seconds
    _save(ledger, attempts)


def finish(ledger: Path, sweep: Path, status: int) -> None:
    attempts = _under_way(ledger)
    attempts[-1]["end"] = _now()
    attempts[-1]["exit_status"] = status
    _save(ledger, attempts)
    _write_timing(ledger, sweep, attempts, status)


def close(ledger: Path, sweep: Path) -> None:
    attempts = _under_way(ledger)
    _end_at_last_write(attempts[-1], sweep, _now())
    _save(ledger, attempts)
    _write_timing(ledger, sweep, attempts, None)


def _write_timing(ledger: Path, sweep: Path, attempts: list[dict], status: int | None) -> None:
    seconds = [a["end"] - a["start"] - a.get("paused_seconds", 0.0) for a in attempts]
    finished = len(list(sweep.glob("*/seeds=*/seed=*/summary.json")))
    timing = {
        "command": "bash experiments/run_fig4_lockstep.sh (make reproduce-pixelworld)",
        "commits": sorted({a["commit"] for a in attempts}),
        "date": datetime.date.today().isoformat(),
        "methods": 6,
        "seeds": 20,
        "iterations": 50,
        "seconds": round(sum(seconds), 1),
        "attempts": [round(s, 1) for s in seconds],
        "reconstructed_ends": sum(bool(a.get("end_reconstructed")) for a in attempts),
        "paused_seconds": round(sum(a.get("paused_seconds", 0.0) for a in attempts), 1),
        "resumed": len(attempts) > 1,
        "finished_trials": finished,
        "partial": finished < TRIALS,
        "exit_status": status,
    }
    (ledger.parent / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    print(
        f"{finished} of {TRIALS} trials finished; {sum(seconds):.0f} s in {len(seconds)} attempt(s)"
    )


if __name__ == "__main__":
    command, ledger = sys.argv[1], Path(sys.argv[2])
    sweep = Path(sys.argv[3])
    if command == "start":
        start(ledger, sweep)
    elif command == "finish":
        finish(ledger, sweep, int(sys.argv[4]))
    elif command == "close":
        close(ledger, sweep)
    elif command == "paused":
        paused(ledger, float(sys.argv[3]))
    else:
        sys.exit(f"unknown command {command!r}: start or finish")
