#!/usr/bin/env bash
# Fig. 5 on tetherball_hard with MORE's entropy bound (0.1 nats an iteration) and the mean's
# own trust-region step (policy.step_split=mean_first), the settings at which rwPCA nears the
# paper's 0.85 (docs/results/tetherball_long/), into docs/results/fig5_hard_split
# (experiments/run_fig5_variant.sh: resumable, committed trials restored on a fresh clone).
# About 16-25 min of one core a block of 5 trials.
#   bash experiments/run_fig5_hard_split.sh
#   COPY_ONLY=1 bash experiments/run_fig5_hard_split.sh   # copy and report what has finished
exec bash "$(dirname "$0")/run_fig5_variant.sh" fig5_hard_split tetherball_hard \
  "policy.max_entropy_drop=0.1 policy.step_split=mean_first eval.every=10" \
  "Tetherball (Fig. 5), tetherball_hard, entropy bound 0.1 and mean_first"
