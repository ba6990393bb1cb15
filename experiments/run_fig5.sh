#!/usr/bin/env bash
# Fig. 5 on both tetherball presets (task=tetherball, task=tetherball_hard): five methods x 10
# trials x 100 iterations, evaluation (200 noise-free turns) every 10 as in
# run_fig5_plain_refit.sh, with the defaults (trust region, dims_rule=controller,
# standardised contexts, first refit once the window is full). Trials 0-4 of both presets run
# first, then 5-9, so a stopped sweep has the same trials for every method. Resumable: finished
# runs are skipped, interrupted ones resume.
#   bash experiments/run_fig5.sh [SWEEP_ROOT]
set -u
ROOT=${1:-docs/results/fig5/runs}
PY=${PY:-.venv/bin/python}
sweep() {  # preset first-seed last-seed
  $PY -m rwdr.train -m hydra/launcher=parallel task=$1 task.nthread=1 "seed=range($2,$(($3 + 1)))" \
    +method=none,pre_pca,cmi,pca,rwpca skip_finished=true resume=true log.progress=false eval.every=10 \
    hydra.sweep.dir=$ROOT/$1 'hydra.sweep.subdir="${method}/seed=${seed}"'
}
for block in "0 4" "5 9"; do
  sweep tetherball $block
  sweep tetherball_hard $block
done
for preset in tetherball tetherball_hard; do
  $PY -m rwdr.report $ROOT/$preset --expected-seeds 10 --title "Tetherball (Fig. 5), $preset"
done
