"""Milliseconds per DDPG update per trial at K = 1 and K = 5 trials in lockstep (pixelworld's
441 features, the default DDPG config: batch 64, 400-300 networks, fused Adam, subnormals
flushed), one torch thread, random minibatches: 20 warm-up updates, then the best of 3 rounds
of UPDATES (default 300). docs/method.md, "Defaults", quotes it.

    python experiments/ddpg_update_cost.py [UPDATES] [--hidden=W1,W2] [--trials=1,5] [--flops]

``--hidden=8,8``: networks that far narrower, so that what is left of an update's time is its fixed
cost (Python, vmap, TorchRL's calls, kernel launches), which a faster device does not remove.
``--trials=1,5,20``: the lockstep sizes to time (default 1 and 5).
``--flops``: also count one update's floating-point operations (torch.utils.flop_counter: the
matrix products forward and backward, 2 per multiply-add; Adam, the soft update and the
elementwise ops are not counted) per trial, as the GPU estimate of docs/results/ddpg_budget uses.
"""

import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from rwdr.baselines.ddpg import LOSS_KEYS, make_lockstep_learner
from rwdr.config import register_configs
from rwdr.tasks import make_task

torch.set_num_threads(1)
torch.set_flush_denormal(True)  # baseline.flush_denormal, as a run sets it
register_configs()
conf = str(Path(__file__).resolve().parents[1] / "conf")
with initialize_config_dir(config_dir=conf, version_base="1.3"):
    cfg = compose("config", overrides=["baseline=ddpg"])
args = [a for a in sys.argv[1:] if not a.startswith("--")]
flags = dict(a[2:].partition("=")[::2] for a in sys.argv[1:] if a.startswith("--"))
updates = int(args[0]) if args else 300
if "hidden" in flags:
    cfg.baseline.hidden = [int(w) for w in flags["hidden"].split(",")]
task = make_task(cfg.task, torch.device("cpu"))
spec = task.make_env(1, 0).action_spec_unbatched
n, f = cfg.baseline.batch_size, task.n_features
for trials in [int(k) for k in flags.get("trials", "1,5").split(",")]:
    learner = make_lockstep_learner(cfg.baseline, list(range(trials)), f, spec, torch.device("cpu"))

    def batch(trials: int, g: torch.Generator) -> TensorDict:
        shape = (trials, n)
        flag = torch.zeros(*shape, 1, dtype=torch.bool)
        return TensorDict(
            observation=torch.randint(-1, 3, (*shape, f), generator=g).float(),
            action=(torch.rand(*shape, 2, generator=g) - 0.5) * 0.1,
            next=TensorDict(
                observation=torch.randint(-1, 3, (*shape, f), generator=g).float(),
                reward=torch.randn(*shape, 1, generator=g),
                done=flag,
                terminated=flag.clone(),
                batch_size=shape,
            ),
            batch_size=shape,
        ).select(*LOSS_KEYS)

    g = torch.Generator().manual_seed(0)
    batches = [batch(trials, g) for _ in range(20)]
    for b in batches:
        learner.update(b, [True] * trials)
    rounds, cpu = [], []
    for _ in range(3):
        start, start_cpu = time.perf_counter(), time.process_time()
        for i in range(updates):
            learner.update(batches[i % 20], [True] * trials)
        rounds.append(1000 * (time.perf_counter() - start) / updates / trials)
        cpu.append(1000 * (time.process_time() - start_cpu) / updates / trials)
    print(f"K={trials}: {min(rounds):.2f} ms per update per trial (rounds {rounds})", flush=True)
    # the process's own CPU time: what the update costs a core, whatever else loads the machine
    print(f"K={trials}: {min(cpu):.2f} ms CPU time per update per trial (rounds {cpu})", flush=True)
    if "flops" in flags:
        # flop_counter's own mode tracks modules, which tensordict's modules refuse: its
        # per-op formulas, counted by a plain dispatch mode
        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils.flop_counter import flop_registry

        class Flops(TorchDispatchMode):
            total = 0

            def __torch_dispatch__(self, func, types, fargs=(), kwargs=None):
                out = func(*fargs, **(kwargs or {}))
                count = flop_registry.get(func._overloadpacket)
                if count is not None:  # the registry's formulas take the tensors' shapes
                    Flops.total += count(*fargs, **(kwargs or {}), out_val=out)
                return out

        with Flops():
            learner.update(batches[0], [True] * trials)
        counter = Flops
        per_trial = counter.total / trials
        print(f"K={trials}: {per_trial / 1e9:.3f} GFLOP per update per trial (matmuls)", flush=True)
