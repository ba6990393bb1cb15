#!/usr/bin/env bash
# Fig. 4 at the full protocol (SPEC: 50 iterations, evaluation every 5, 20 seeds) with the code
# of commit 7b47ffe (composed controller map, re-whitened dual restarts), seeds as the outer loop.
# Resumable: rerun the same line to finish the seeds an interrupted session left.
set -x
make reproduce-pixelworld SWEEP_DIR=outputs/reproduce/pixelworld_full SEEDS=20
