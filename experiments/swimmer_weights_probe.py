"""Do REPS's sample weights favour the better episodes while a Swimmer-v5 run with walks swims
backwards? One run (``rwdr.fit``) printing one JSON line per refit: the correlation between
each episode's total weight and its return, the batch's mean episode return and its weighted
mean, and the reducer's dims; then the run's noise-free evaluations (docs/method.md,
"Dimension rules", session 12).

    .venv/bin/python experiments/swimmer_weights_probe.py 2 30 rwpca \\
        > docs/results/gym_distractors_union/swimmer/probe/weights_threshold_seed2.jsonl
"""

from __future__ import annotations

import json
import sys

import torch

import rwdr
import rwdr.refit
from rwdr.refit import episode_ids

PROTOCOL = [  # the Gymnasium benchmark's (experiments/gym_benchmark.yaml), with 60 walks
    "task.episodes=10",
    "eval.episodes=10",
    "eval.every=5",
    "task.distractors.dims=60",
]
_refit_controller = rwdr.refit.RefitStepper._refit_controller


def recorded(self, result, phi, actions, returns, reduced=None, steps=None):
    weights = result["weights"].to(torch.float64)
    weights = weights / weights.sum()
    episodes = episode_ids(steps)
    episode_returns = returns.to(torch.float64)[steps.reshape(-1) == 0]  # return to go at t = 0
    totals = torch.zeros(episode_returns.shape[0], dtype=torch.float64)
    totals = totals.index_add_(0, episodes, weights)
    record = {
        "refit": self.iterations_done,
        "corr_episode_weight_return": float(
            torch.corrcoef(torch.stack([totals, episode_returns]))[0, 1]
        ),
        "mean_episode_return": float(episode_returns.mean()),
        "weighted_episode_return": float(totals @ episode_returns),
        "dims_before": self.reducer.n_components,
    }
    print(json.dumps(record), flush=True)
    return _refit_controller(self, result, phi, actions, returns, reduced, steps)


def main(seed: int, iterations: int, reducer: str, *overrides: str) -> None:
    rwdr.refit.RefitStepper._refit_controller = recorded
    result = rwdr.fit(
        "Swimmer-v5",
        reducer=reducer,
        iterations=iterations,
        seed=seed,
        overrides=[
            *PROTOCOL,
            "threads=1",
            "log.progress=false",
            "log.tensorboard=false",
            *overrides,
        ],
    )
    for row in result.metrics:
        if row.get("eval_return") is not None:
            print(json.dumps({"iteration": row["iteration"], "eval_return": row["eval_return"]}))


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], *sys.argv[4:])
