#!/usr/bin/env bash
# Pixelworld: none / pca / rwpca with and without the trust-region refit, and the three
# dimension rules for pca and rwpca with it; 5 seeds x 50 iterations (the Fig. 4 protocol),
# seeds as the outer loop. Resumable: finished runs are skipped, interrupted ones resume.
#   bash experiments/run_pixelworld_trust_region.sh [SWEEP_ROOT] [SEEDS]
set -u
ROOT=${1:-docs/results/pixelworld_trust_region/runs}
SEEDS=${2:-5}
PY=${PY:-.venv/bin/python}
sweep() {  # condition-name methods seed overrides...
  local name=$1 methods=$2 seed=$3; shift 3
  $PY -m rwdr.train -m hydra/launcher=parallel seed=$seed +method=$methods \
    skip_finished=true resume=true log.progress=false iterations=50 eval.every=5 "$@" \
    hydra.sweep.dir=$ROOT/$name 'hydra.sweep.subdir="${method}/seed=${seed}"'
}
for seed in $(seq 0 $((SEEDS - 1))); do
  sweep trust_region none,pca,rwpca $seed policy.trust_region=true
  sweep plain none,pca,rwpca $seed policy.trust_region=false
  sweep trust_region_controller pca,rwpca $seed policy.trust_region=true reducer.dims_rule=controller
  sweep trust_region_monotone pca,rwpca $seed policy.trust_region=true reducer.dims_rule=monotone
done
for name in trust_region plain trust_region_controller trust_region_monotone; do
  $PY -m rwdr.report $ROOT/$name --expected-seeds $SEEDS --title "pixelworld, $name"
done
