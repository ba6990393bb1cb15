#!/usr/bin/env bash
set -x
for m in rwpca pca; do
  .venv/bin/python -m rwdr.train -m hydra/launcher=parallel +method=$m \
    reducer.dims_rule=monotone 'seed=range(0,3)' skip_finished=true log.progress=false \
    iterations=30 eval.every=5 hydra.sweep.dir=outputs/reproduce/pixelworld_variants \
    'hydra.sweep.subdir="${method}_monotone/seed=${seed}"'
done
