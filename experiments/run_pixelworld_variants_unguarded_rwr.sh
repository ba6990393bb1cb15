#!/usr/bin/env bash
set -x
V=outputs/reproduce/pixelworld_variants
for m in rwpca pca; do
  .venv/bin/python -m rwdr.train -m hydra/launcher=parallel +method=$m algo.standardize=false algo.ridge=0 \
    'seed=range(0,3)' skip_finished=true log.progress=false iterations=30 eval.every=5 \
    hydra.sweep.dir=$V 'hydra.sweep.subdir="${method}_unguarded/seed=${seed}"'
done
.venv/bin/python -m rwdr.train -m hydra/launcher=parallel +method=rwpca algo=rwr \
  'seed=range(0,3)' skip_finished=true log.progress=false iterations=30 eval.every=5 \
  hydra.sweep.dir=$V 'hydra.sweep.subdir="${method}_rwr/seed=${seed}"'
