#!/usr/bin/env bash
# Fig. 4 at the full protocol (6 methods x 20 seeds x 50 iterations, 1000-episode
# evaluation every 5) through `make reproduce-pixelworld` (lockstep blocks of 20 seeds, DDPG in
# blocks of 5, one job per core), timed from start to report. Writes the run folders to
# docs/results/fig4_lockstep/runs and docs/results/fig4_lockstep/{timing.json,table.md,...}.
# Resumable (rerun the same command): the timing of a resumed sweep adds up the attempts and is
# marked resumed; an attempt killed with its session ends at the sweep's last write before the
# next one (experiments/sweep_attempts.py). Run it from a clean checkout or a
# `git worktree` at a fixed commit.
#   bash experiments/run_fig4_lockstep.sh
set -u
SWEEP=${SWEEP:-docs/results/fig4_lockstep/runs}
OUT=docs/results/fig4_lockstep
PY=${PY:-.venv/bin/python}
mkdir -p "$OUT"
LEDGER="$OUT/attempts.json"
"$PY" experiments/sweep_attempts.py start "$LEDGER" "$SWEEP"
# -o: the venv is made and installed already (a worktree reuses the checkout's)
make -o .venv/.installed reproduce-pixelworld PY="$PY" SWEEP_DIR="$SWEEP"
status=$?
"$PY" experiments/sweep_attempts.py finish "$LEDGER" "$SWEEP" "$status"
"$PY" -m rwdr.report "$SWEEP" --expected-seeds 20 --out "$OUT" --title "Pixelworld (Fig. 4), full protocol, trials in lockstep"
