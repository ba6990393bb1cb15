#!/usr/bin/env bash
# Fig. 5 with the quadratic context basis (task.context_features=quadratic: 230 features of the
# 20 context variables; issue 26, item 2) on tetherball_hard, or on the preset given
# (TASK=tetherball), into docs/results/fig5_quadratic_<hard|plain>
# (experiments/run_fig5_variant.sh: resumable, committed trials restored on a fresh clone).
# About 17-20 min of one core a block of 5 trials (measured 2026-12-21 on tetherball_hard).
#   bash experiments/run_fig5_quadratic.sh
#   TASK=tetherball bash experiments/run_fig5_quadratic.sh
#   COPY_ONLY=1 bash experiments/run_fig5_quadratic.sh   # copy and report what has finished
TASK=${TASK:-tetherball_hard}
NAME=fig5_quadratic_$([ "$TASK" = tetherball_hard ] && echo hard || echo plain)
exec bash "$(dirname "$0")/run_fig5_variant.sh" "$NAME" "$TASK" \
  "task.context_features=quadratic eval.every=10" \
  "Tetherball (Fig. 5), $TASK, quadratic context basis"
