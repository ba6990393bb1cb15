#!/usr/bin/env bash
# Issue 25 item 2: DDPG's updates_per_step settings one after another (cheapest first), each 5
# seeds in lockstep for ITERATIONS iterations; a finished setting is skipped on a rerun.
#   nice -n 10 bash experiments/run_ddpg_budget.sh [ITERATIONS] [UPS ...]
set -u
ITERATIONS=${1:-5}
shift || true
SETTINGS=${*:-0.03 0.1 0.3}
PY=${PY:-.venv/bin/python}
mkdir -p docs/results/ddpg_budget/runs
for ups in $SETTINGS; do
	OMP_NUM_THREADS=1 "$PY" experiments/ddpg_budget.py run "$ups" "$ITERATIONS" \
		>"docs/results/ddpg_budget/runs/ups_$ups.log" 2>&1 || exit $?
done
