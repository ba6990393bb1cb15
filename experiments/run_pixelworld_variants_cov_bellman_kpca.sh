#!/usr/bin/env bash
# pca_bellman was rerun once with resume=true (see docs/results/pixelworld_variants/table.md).
# Remaining issue-4 variants (seeds 0-2, 30 iterations, eval every 5), same folder as run_variants2/3.
set -x
V=outputs/reproduce/pixelworld_variants
COMMON=(hydra/launcher=parallel 'seed=range(0,3)' skip_finished=true log.progress=false
        iterations=30 eval.every=5 hydra.sweep.dir=$V)
.venv/bin/python -m rwdr.train -m "${COMMON[@]}" +method=rwpca reducer.weighting=cov \
  'hydra.sweep.subdir="${method}_cov/seed=${seed}"'
for m in rwpca pca; do
  .venv/bin/python -m rwdr.train -m "${COMMON[@]}" +method=$m algo.advantage=bellman \
    'hydra.sweep.subdir="${method}_bellman/seed=${seed}"'
done
.venv/bin/python -m rwdr.train -m "${COMMON[@]}" +method=rwpca reducer=kpca \
  'hydra.sweep.subdir="${method}_kpca/seed=${seed}"'
.venv/bin/python -m rwdr.train -m "${COMMON[@]}" +method=none algo.standardize=false algo.ridge=0 \
  'hydra.sweep.subdir="${method}_unguarded/seed=${seed}"'
