"""A/B timing of one 25 x 1000 pixelworld collection and one 1000-episode evaluation, for
the code on PYTHONPATH (compare a worktree of an older commit with this one):

    git worktree add /tmp/base 613fa45
    for i in 1 2; do
      PYTHONPATH=/tmp/base .venv/bin/python experiments/ab/collect_and_evaluate.py
      PYTHONPATH=$PWD .venv/bin/python experiments/ab/collect_and_evaluate.py
    done

The controller is rwPCA fitted on random features (about 430 dimensions), so both sides act
through the same-sized reducer.
"""

import sys
import time

import torch

import rwdr
from rwdr.bench import FULL, pixelworld_config
from rwdr.evaluate import evaluate
from rwdr.train import build_reducer, make_collector, make_head, make_policy, make_task

torch.set_num_threads(1)
cfg = pixelworld_config(FULL, "reducer=rwpca")
task = make_task(cfg.task, torch.device("cpu"))
torch.manual_seed(0)
phi = torch.randn(3000, 441)
reducer = build_reducer(cfg, task).fit(phi, torch.rand(3000))
head = make_head(cfg, reducer.n_components, task.n_actions)
try:
    policy = make_policy(reducer, head, return_log_prob=False)
except TypeError:  # older code
    policy = make_policy(reducer, head)
collector = make_collector(task.make_env(25, 0), policy, 25000)
batches = iter(collector)
next(batches)
times = []
for _ in range(int(sys.argv[1]) if len(sys.argv) > 1 else 3):
    start = time.perf_counter()
    next(batches)
    times.append(time.perf_counter() - start)
eval_env = task.make_env(1000, 1)
start = time.perf_counter()
evaluate(eval_env, policy, 1000, task.success_keys)
evaluation = time.perf_counter() - start
print(
    rwdr.__file__.split("/")[1:3],
    f"dims {reducer.n_components} collect {sorted(times)[len(times) // 2]:.3f} s",
    f"eval {evaluation:.3f} s",
)
