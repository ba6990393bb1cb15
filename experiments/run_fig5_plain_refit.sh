#!/usr/bin/env bash
# Fig. 5 on tetherball as run in this session: 10 trials x 5 methods, 100 iterations (preset),
# evaluation (200 noise-free turns) every 10 iterations.
set -x
make reproduce-tetherball TB_ARGS="eval.every=10"
