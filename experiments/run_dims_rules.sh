#!/usr/bin/env bash
# The dimension rules of rwPCA on one task, each into
# $ROOT/<rule>/<task>/seed=<s>/ (trials in lockstep; ROOT defaults to outputs/dims_rules, the
# committed runs are in docs/results/dims_rules/runs). Table:
#   .venv/bin/python experiments/dims_rules_table.py $ROOT
# Usage: bash experiments/run_dims_rules.sh TASK ITERATIONS TRIALS RULE [RULE...]
# RULE: threshold | controller | monotone | share | union | union_refit | hysteresis | gradual, optionally
# with a parameter: share@0.9 (reducer.controller_share), hysteresis@5 (reducer.dims_patience),
# union_refit@1.0:0.95 (reducer.controller_share, then reducer.refit_share), union_refit@1.0:p1e-6
# (reducer.controller_share, then reducer.refit_significance); a part h3 on union or union_refit
# sets reducer.fall_patience (union_refit@1.0:p1e-6:h3, union@0.95:h3), a part episode
# reducer.refit_significance_unit=episode (union_refit@1.0:p1e-3:episode), a part f0.5
# reducer.leading_share (union_refit@0.95:0:p1e-6:f0.5; a refit share 0 adds no refit directions),
# a part gate reducer.refit_gate=true (union_refit@0.95:1.0:p1e-6:f0.5:gate), a part w0.8
# reducer.refit_while_below (union_refit@0.95:1.0:p1e-6:f0.5:w0.8), a part m10
# reducer.refit_reads_at_most (union_refit@0.95:1.0:p1e-6:f0.5:gate:w0.8:m10);
# a controller rule with +full keeps every direction while the controller reads nothing
# (reducer.full_until_controller=true): union+full@0.95; any rule with +r1e-6 also keeps the
# directions the actions move (reducer.response_significance=1e-6; +l10: reducer.response_lags=10):
# threshold+r1e-6, union_refit+r1e-6@0.95:1.0:p1e-6:f0.5:gate:w0.8:m10.
# Extra Hydra overrides in $EXTRA (e.g. EXTRA="eval.every=5"); more seeds of a task into
# <task>+<SUFFIX>/ (the table merges them): SUFFIX=5 EXTRA="seed=5" ... TRIALS=15. A rule run
# with settings outside the reducer goes into <rule>+<LABEL>/: LABEL=entropy0.1
# EXTRA="policy.max_entropy_drop=0.1" ...
set -eu
TASK=$1 ITERS=$2 TRIALS=$3
shift 3
PY=${PY:-.venv/bin/python}
for SPEC in "$@"; do
  RULE=${SPEC%@*}
  ARGS=()
  while [[ $RULE == *+* ]]; do  # the rule's +parts, any order
    PART=${RULE##*+}
    RULE=${RULE%+*}
    case $PART in
      full) ARGS+=(reducer.full_until_controller=true) ;;
      r*) ARGS+=(reducer.response_significance="${PART#r}") ;;
      l*) ARGS+=(reducer.response_lags="${PART#l}") ;;
      *) echo "no +$PART" >&2; exit 2 ;;
    esac
  done
  ARGS+=(reducer.dims_rule="$RULE")
  if [[ $SPEC == *@* ]]; then
    VALUE=${SPEC#*@}
    case $RULE in
      share) ARGS+=(reducer.controller_share="$VALUE") ;;
      union|union_refit)  # union_refit@1.0:0.95 = controller_share 1.0, refit_share 0.95;
        # union_refit@1.0:p1e-6 = controller_share 1.0, refit_significance 1e-6;
        # ...:h3 = fall_patience 3
        ARGS+=(reducer.controller_share="${VALUE%%:*}")
        if [[ $VALUE == *:* ]]; then
          for PART in $(echo "${VALUE#*:}" | tr ':' ' '); do
            case $PART in
              h*) ARGS+=(reducer.fall_patience="${PART#h}") ;;
              f*) ARGS+=(reducer.leading_share="${PART#f}") ;;
              gate) ARGS+=(reducer.refit_gate=true) ;;
              w*) ARGS+=(reducer.refit_while_below="${PART#w}") ;;
              m*) ARGS+=(reducer.refit_reads_at_most="${PART#m}") ;;
              episode) ARGS+=(reducer.refit_significance_unit=episode) ;;
              p*) [[ $RULE == union_refit ]] || { echo "no $PART for $RULE" >&2; exit 2; }
                ARGS+=(reducer.refit_significance="${PART#p}") ;;
              *) [[ $RULE == union_refit ]] || { echo "no $PART for $RULE" >&2; exit 2; }
                ARGS+=(reducer.refit_share="$PART") ;;
            esac
          done
        fi ;;
      hysteresis) ARGS+=(reducer.dims_patience="$VALUE") ;;
      *) echo "no parameter for $RULE" >&2; exit 2 ;;
    esac
  fi
  DIR=${ROOT:-outputs/dims_rules}/$SPEC${LABEL:+"+$LABEL"}/$TASK${SUFFIX:+"+$SUFFIX"}
  echo "== $SPEC $TASK -> $DIR"
  "$PY" -m rwdr.train task="$TASK" reducer=rwpca "${ARGS[@]}" iterations="$ITERS" \
    trials="$TRIALS" threads=1 resume=true skip_finished=true log.progress=false log.tensorboard=false ${EXTRA:-} \
    hydra.run.dir="$DIR"
done
