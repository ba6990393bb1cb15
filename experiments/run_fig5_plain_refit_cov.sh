#!/usr/bin/env bash
# Tetherball variant: rwPCA with reducer.weighting=cov (weighted covariance, centred) instead of
# the paper's Cov(D Phi) of the uncentred contexts; same budget as run_tetherball.sh.
set -x
while pgrep -f run_tetherball.sh > /dev/null; do sleep 20; done
.venv/bin/python -m rwdr.train -m hydra/launcher=parallel task=tetherball task.nthread=1 \
  'seed=range(0,10)' +method=rwpca reducer.weighting=cov skip_finished=true resume=true \
  log.progress=false eval.every=10 hydra.sweep.dir=outputs/reproduce/tetherball_variants \
  'hydra.sweep.subdir="${method}_cov/seed=${seed}"'
