#!/usr/bin/env bash
# One Fig. 5 variant: five methods x 10 trials x 100 iterations on a tetherball preset, in
# lockstep blocks of 5 trials (make reproduce-tetherball), one job at a time, into
# outputs/<name>; then every finished trial's metrics, summary and Hydra record are copied to
# docs/results/<name>/runs/<task>/<method>/seed=<k>/ and the report is rebuilt there.
# Resumable: rerun the same command. On a fresh clone, where outputs/ is empty, the trials
# already committed are put back into the sweep folder first, so they are skipped rather than
# run again.
#   bash experiments/run_fig5_variant.sh NAME TASK "HYDRA OVERRIDES" "TITLE"
#   COPY_ONLY=1 bash experiments/run_fig5_variant.sh ...   # copy and report what has finished
# The variants: experiments/run_fig5_hard_split.sh, experiments/run_fig5_quadratic.sh.
set -u
NAME=$1 TASK=$2 ARGS="$3 hydra.launcher.n_jobs=1" TITLE=$4
PY=${PY:-.venv/bin/python}
METHODS=${METHODS:-rwpca,pca,none,pre_pca,cmi}
SWEEP=outputs/$NAME
RUNS=docs/results/$NAME/runs/$TASK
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
  make reproduce-tetherball TB_TASK="$TASK" TB_TRIALS=10 TB_BLOCK=5 \
    TB_METHODS="$METHODS" TB_ARGS="$ARGS" TB_SWEEP_DIR="$SWEEP"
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
if compgen -G "$RUNS/*/seed=*/summary.json" > /dev/null; then
  "$PY" -m rwdr.report "$RUNS" --expected-seeds 10 --out "docs/results/$NAME" --title "$TITLE"
fi
exit $status
