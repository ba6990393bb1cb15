"""A/B timing of one 25 x 1000 pixelworld collection and one 1000-episode evaluation, for
the code on PYTHONPATH (issue 6: compare a worktree of an older commit with this one):

    git worktree add /tmp/base 613fa45
    for i in 1 2; do
      PYTHONPATH=/tmp/base .venv/bin/python docs/results/commands/ab/collect_and_evaluate.py
      PYTHONPATH=$PWD .venv/bin/python docs/results/commands/ab/collect_and_evaluate.py
    done

The controller is rwPCA fitted on random features (about 430 dimensions), so both sides act
through the same-sized reducer.
"""

import sys
import time

import torch

import rwdr
from rwdr.bench import pixelworld_config, FULL
from rwdr.train import make_task, build_reducer, make_head, make_policy, make_collector
from rwdr.evaluate import evaluate

torch.set_num_threads(1)
cfg = pixelworld_config(FULL, "reducer=rwpca")
task = make_task(cfg.task, torch.device("cpu"))
torch.manual_seed(0)
phi = torch.randn(3000, 441)
reducer = build_reducer(cfg, task).fit(phi, torch.rand(3000))
head = make_head(cfg, reducer.n_components, task.n_actions)
try:
    policy = make_policy(reducer, head, return_log_prob=False)
except TypeError:
    policy = make_policy(reducer, head)
col = make_collector(task.make_env(25, 0), policy, 25000)
it = iter(col)
next(it)
ts = []
for _ in range(int(sys.argv[1]) if len(sys.argv) > 1 else 3):
    t = time.perf_counter()
    next(it)
    ts.append(time.perf_counter() - t)
ev = task.make_env(1000, 1)
t = time.perf_counter()
evaluate(ev, policy, 1000, task.success_keys)
te = time.perf_counter() - t
print(
    rwdr.__file__.split("/")[1:3],
    "dims",
    reducer.n_components,
    "collect",
    sorted(ts)[len(ts) // 2],
    "eval",
    te,
)
