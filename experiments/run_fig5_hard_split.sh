#!/usr/bin/env bash
# Fig. 5 on tetherball_hard with MORE's entropy bound (0.1 nats an iteration) and the mean's
# own trust-region step (policy.step_split=mean_first), the settings at which rwPCA nears the
# paper's 0.85 (docs/results/tetherball_long/): five methods x 10 trials x 100 iterations, in
# lockstep blocks of 5 trials (make reproduce-tetherball), one job at a time, into
# outputs/fig5_hard_split; then every finished trial's metrics, summary and Hydra record are
# copied to docs/results/fig5_hard_split/runs/tetherball_hard/<method>/seed=<k>/ and the report
# is rebuilt there. Resumable: rerun the same command. On a fresh clone, where outputs/ is
# empty, the trials already committed are put back into the sweep folder first, so they are
# skipped rather than run again.
# About 16-25 min of one core a block of 5 trials.
#   bash experiments/run_fig5_hard_split.sh
#   COPY_ONLY=1 bash experiments/run_fig5_hard_split.sh   # copy and report what has finished
set -u
PY=${PY:-.venv/bin/python}
SWEEP=outputs/fig5_hard_split
RUNS=docs/results/fig5_hard_split/runs/tetherball_hard
ARGS="policy.max_entropy_drop=0.1 policy.step_split=mean_first eval.every=10 hydra.launcher.n_jobs=1"
block_of() { [ "$1" -lt 5 ] && echo "seeds=0-4" || echo "seeds=5-9"; }
status=0
if [ -z "${COPY_ONLY:-}" ]; then
  for committed in "$RUNS"/*/seed=*; do
    [ -f "$committed/summary.json" ] || continue
    method=$(basename "$(dirname "$committed")") seed=${committed##*=}
    run="$SWEEP/$method/$(block_of "$seed")/seed=$seed"
    [ -e "$run" ] && continue
    mkdir -p "$run" && cp -r "$committed"/. "$run"/
  done
  make reproduce-tetherball TB_TASK=tetherball_hard TB_TRIALS=10 TB_BLOCK=5 \
    TB_METHODS=rwpca,pca,none,pre_pca,cmi TB_ARGS="$ARGS" TB_SWEEP_DIR="$SWEEP"
  status=$?
fi
for run in "$SWEEP"/*/seeds=*/seed=*; do
  [ -f "$run/summary.json" ] || continue   # unfinished trials stay out
  method=$(basename "$(dirname "$(dirname "$run")")")
  target="$RUNS/$method/$(basename "$run")"
  mkdir -p "$target/.hydra"
  cp "$run/metrics.csv" "$run/summary.json" "$target/"
  cp "$(dirname "$run")"/.hydra/*.yaml "$target/.hydra/"   # a lockstep block's Hydra record
done
"$PY" -m rwdr.report "$RUNS" --expected-seeds 10 --out docs/results/fig5_hard_split \
  --title "Tetherball (Fig. 5), tetherball_hard, entropy bound 0.1 and mean_first"
exit $status
