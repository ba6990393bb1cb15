"""5 seeds of DDPG in lockstep on pixelworld at one updates_per_step:
python experiments/ddpg_lockstep_ups.py UPS ITERATIONS OUTDIR"""

import json
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from rwdr.baselines.ddpg import run_ddpg_trials
from rwdr.config import register_configs
from rwdr.tasks import make_task

torch.set_num_threads(1)

register_configs()
ups, iterations, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
with initialize_config_dir(
    config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"
):
    cfg = compose(
        "config",
        overrides=[
            "baseline=ddpg",
            f"baseline.updates_per_step={ups}",
            f"iterations={iterations}",
            "log.progress=false",
        ],
    )
task = make_task(cfg.task, torch.device("cpu"))
t = time.perf_counter()
summaries = run_ddpg_trials(cfg, task, [(s, out / f"seed={s}") for s in range(5)])
print(
    json.dumps(
        {
            "ups": ups,
            "iterations": iterations,
            "wall_s": time.perf_counter() - t,
            "final_eval_return": [s["final_eval_return"] for s in summaries],
        }
    ),
    flush=True,
)
