#!/usr/bin/env bash
# Issue 16: Fig. 4 at the full protocol (6 methods x 20 seeds x 50 iterations, 1000-episode
# evaluation every 5) through `make reproduce-pixelworld` (lockstep blocks of 20 seeds, DDPG in
# blocks of 5, one job per core), timed from start to report. Writes the run folders to
# outputs/fig4_lockstep/pixelworld and docs/results/fig4_lockstep/{timing.json,table.md,...}.
# Resumable (rerun the same command): the timing of a resumed sweep adds up the attempts and is
# marked resumed. Run it from a clean checkout or a `git worktree` at a fixed commit.
#   bash docs/results/commands/run_fig4_lockstep.sh
set -u
SWEEP=${SWEEP:-outputs/fig4_lockstep/pixelworld}
OUT=docs/results/fig4_lockstep
PY=${PY:-.venv/bin/python}
mkdir -p "$OUT"
start=$(date +%s)
# -o: the venv is made and installed already (a worktree reuses the checkout's)
make -o .venv/.installed reproduce-pixelworld PY="$PY" SWEEP_DIR="$SWEEP"
status=$?
end=$(date +%s)
"$PY" - "$SWEEP" "$OUT" "$((end - start))" "$status" <<'PYEOF'
import json, pathlib, subprocess, sys, datetime
sweep, out, seconds, status = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
timing = out / "timing.json"
before = json.loads(timing.read_text()) if timing.exists() else None
finished = len(list(sweep.glob("*/seeds=*/seed=*/summary.json")))
attempts = (before or {}).get("attempts", []) + [seconds]
json.dump(
    {
        "command": "bash docs/results/commands/run_fig4_lockstep.sh (make reproduce-pixelworld)",
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
        "date": datetime.date.today().isoformat(),
        "methods": 6, "seeds": 20, "iterations": 50,
        "seconds": sum(attempts), "attempts": attempts, "resumed": len(attempts) > 1,
        "finished_trials": finished, "partial": finished < 120, "exit_status": status,
    },
    timing.open("w"), indent=2,
)
print(f"{finished} of 120 trials finished; {sum(attempts)} s in {len(attempts)} attempt(s)")
PYEOF
"$PY" -m rwdr.report "$SWEEP" --expected-seeds 20 --out "$OUT" --title "Pixelworld (Fig. 4), full protocol, trials in lockstep"
