#!/usr/bin/env bash
# (The DDPG line ran with SEEDS=2; the session ran it after the REPS lines.)
# The reduced Fig. 4 protocol run in this session (see README): 30 iterations, eval every 5.
set -x
make reproduce-pixelworld SEEDS=10 METHODS=rwpca,pca REPRO_ARGS="iterations=30 eval.every=5"
make reproduce-pixelworld SEEDS=5 METHODS=none,pre_pca,cmi REPRO_ARGS="iterations=30 eval.every=5"
make reproduce-pixelworld SEEDS=2 METHODS=ddpg REPRO_ARGS="iterations=30 eval.every=5"
