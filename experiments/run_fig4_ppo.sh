#!/usr/bin/env bash
# Fig. 4's PPO rows (issue 25): PPO at the literature's settings (+method=ppo) on pixelworld's
# full protocol, one job per seed (PPO does not run trials in lockstep), one job at a time, into
# outputs/fig4_ppo; then every finished seed's metrics, summary and Hydra record are copied to
# docs/results/fig4_lockstep/runs/ppo/seed=<k>/ and Fig. 4's report is rebuilt. Resumable: rerun
# the same command (finished seeds are skipped, a killed one resumes from its checkpoint). On a
# fresh clone, where outputs/ is empty, the seeds already committed are put back into the sweep
# folder first, so they are skipped rather than run again.
# About 40 min a seed on one core here.
#   bash experiments/run_fig4_ppo.sh            # seeds 0-9
#   SEEDS=20 bash experiments/run_fig4_ppo.sh   # seeds 0-19
#   COPY_ONLY=1 bash experiments/run_fig4_ppo.sh   # copy and report what has finished
set -u
PY=${PY:-.venv/bin/python}
SEEDS=${SEEDS:-10}
SWEEP=outputs/fig4_ppo
RUNS=docs/results/fig4_lockstep/runs
status=0
if [ -z "${COPY_ONLY:-}" ]; then
  for committed in "$RUNS"/ppo/seed=*; do
    [ -f "$committed/summary.json" ] || continue
    run="$SWEEP/ppo/$(basename "$committed")"
    [ -e "$run" ] && continue
    mkdir -p "$run" && cp -r "$committed"/. "$run"/
  done
  "$PY" -m rwdr.train -m hydra/launcher=parallel hydra.launcher.n_jobs=1 task=pixelworld \
    +method=ppo "seed=range(0,$SEEDS)" iterations=50 eval.every=5 skip_finished=true \
    resume=true log.progress=false hydra.sweep.dir="$SWEEP" \
    'hydra.sweep.subdir="${rwdr_job_subdir:${method},${seed},${trials}}"'
  status=$?
fi
for run in "$SWEEP"/ppo/seed=*; do
  [ -f "$run/summary.json" ] || continue   # unfinished seeds stay out of Fig. 4
  target="$RUNS/ppo/$(basename "$run")"
  mkdir -p "$target/.hydra"
  cp "$run/metrics.csv" "$run/summary.json" "$target/"
  cp "$run"/.hydra/*.yaml "$target/.hydra/"
done
"$PY" -m rwdr.report "$RUNS" --expected-seeds 20 --out docs/results/fig4_lockstep \
  --title "Pixelworld (Fig. 4), full protocol, 20 seeds in lockstep"
exit $status
