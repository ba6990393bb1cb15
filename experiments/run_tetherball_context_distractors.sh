#!/usr/bin/env bash
# A short, partial run of the distractor contexts (issue 26 item 3; not Fig. 5):
# task=tetherball_hard task.context_distractors=40 (20 real + 40 opponent-state variables),
# reducer none, pca, rwpca (+method=...), 2 trials in lockstep (seeds 0-1), 20 iterations,
# one core (threads=1, task.nthread=1), one method after another. Resumable: finished runs are
# skipped.
#   bash experiments/run_tetherball_context_distractors.sh [ROOT]
set -u
ROOT=${1:-docs/results/tetherball_context_distractors/runs}
PY=${PY:-.venv/bin/python}
for method in none pca rwpca; do
  $PY -m rwdr.train task=tetherball_hard task.context_distractors=40 +method=$method \
    trials=2 seed=0 iterations=20 threads=1 task.nthread=1 log.progress=false \
    skip_finished=true resume=true hydra.run.dir=$ROOT/$method
done
