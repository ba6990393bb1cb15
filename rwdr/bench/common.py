"""What the bench items share: sizes, configs, side-by-side timing, tables, a first batch."""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from hydra import compose, initialize_config_dir

from rwdr.builders import (
    make_collector,
)
from rwdr.config import conf_dir
from rwdr.envs.pixelworld import PixelWorldEnv
from rwdr.policies import LinearGaussianHead, make_policy
from rwdr.reducers import ReturnWeightedPCA, make_reducer

ROOT = Path(__file__).resolve().parents[2]
CONF = conf_dir()
METHODS = ("none", "pre_pca", "cmi", "pca", "rwpca", "ddpg")
SUCCESS_KEYS = {"coin_rate": "coin_collected", "delivery_rate": "delivered"}


# ------------------------------------------------------------------------------------ sizes
@dataclass(frozen=True)
class Sizes:
    """Every size the bench uses; ``QUICK`` is a smoke run, ``FULL`` the paper's protocol."""

    episodes: int  # pixelworld rows per batch (paper: 25)
    horizon: int  # steps per episode (paper: 1000)
    eval_episodes: int  # noise-free evaluation rows (paper: 1000)
    env_batches: tuple[int, ...]  # item 5
    env_seconds: float  # item 5, per timed window
    trial_iterations: int  # item 6: iterations actually run per method
    trial_overrides: tuple[str, ...] = ()  # item 6 and 7: extra config overrides
    sweep_iterations: int = 50  # the protocol that item 6 projects to
    sweep_eval_every: int = 5
    sweep_seeds: int = 20
    sweep_jobs: int = 2  # one job per core
    memory_runs: tuple[str, ...] = ("rwpca", "pre_pca")
    memory_iterations: int = 2
    memory_limit_gb: float = 2.0
    scipy_max_iter: int = 15000  # item 3
    lockstep_trials: tuple[int, ...] = (1, 5, 10, 20)  # item 8
    lockstep_iterations: int = 5
    gym_episodes: int = 10  # item 9: InvertedPendulum-v5 rows
    gym_horizon: int = 1000
    gym_more_rows: tuple[int, ...] = (25, 50)  # item 9: the ratio as rows are added
    gym_rounds: int = 3  # item 9: each seed's fastest of this many interleaved rounds a side


FULL = Sizes(
    episodes=25,
    horizon=1000,
    eval_episodes=1000,
    env_batches=(25, 1000),
    env_seconds=2.0,
    trial_iterations=4,
)
QUICK = Sizes(
    episodes=4,
    horizon=40,
    eval_episodes=8,
    env_batches=(25, 100),
    env_seconds=0.05,
    trial_iterations=2,
    trial_overrides=(
        "reducer.pretrain_samples=200",
        "reducer.landmarks=40",
        "algo.solver.max_iter=20",
    ),
    memory_runs=("rwpca",),
    memory_iterations=1,
    scipy_max_iter=20,
    lockstep_trials=(1, 2),
    lockstep_iterations=3,
    gym_episodes=2,
    gym_horizon=30,
    gym_more_rows=(),
    gym_rounds=1,
)


def task_overrides(sizes: Sizes) -> list[str]:
    return [
        f"task.episodes={sizes.episodes}",
        f"task.horizon={sizes.horizon}",
        f"eval.episodes={sizes.eval_episodes}",
    ]


def run_config(*overrides: str):
    """The run config ``python -m rwdr.train <overrides>`` would get (no TensorBoard, no
    progress bar)."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(
            "config", overrides=["log.tensorboard=false", "log.progress=false", *overrides]
        )


def pixelworld_config(sizes: Sizes, *overrides: str):
    """:func:`run_config` of pixelworld at ``sizes``."""
    return run_config(*task_overrides(sizes), *sizes.trial_overrides, *overrides)


def method_overrides(sizes: Sizes, method: str) -> list[str]:
    """The sizes' extra overrides that ``+method=<method>`` uses (the command line refuses a
    key its reducer, algorithm or baseline does not use)."""
    from rwdr.config import inapplicable_overrides

    cfg = pixelworld_config(dataclasses.replace(sizes, trial_overrides=()), f"+method={method}")
    unused = inapplicable_overrides(cfg, list(sizes.trial_overrides))
    return [o for o in sizes.trial_overrides if o not in unused]


# ----------------------------------------------------------------------------------- timing
def side_by_side(candidates: dict[str, Callable[[], object]], repeats: int) -> dict[str, list]:
    """Wall times of each candidate, run in turn ``repeats`` times after one warm-up each."""
    for fn in candidates.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(repeats):
        for name, fn in candidates.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return times


def median(values) -> float:
    return statistics.median(values)


def spread(values) -> str:
    """``min-max`` of the repeats, to show the noise next to a median."""
    return f"{min(values):.3g}-{max(values):.3g}"


def yes_no(met: bool) -> str:
    return "**met**" if met else "**not met**"


@dataclass
class Section:
    """One item of the report: a title, a markdown body, and its one-line console summary."""

    title: str
    body: list[str]
    summary: str
    extra: dict = field(default_factory=dict)


def table_row(cells: list) -> str:
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def table(header: list[str], rows: list[list]) -> list[str]:
    lines = [table_row(header), "|" + "|".join("---" for _ in header) + "|"]
    return lines + [table_row(row) for row in rows]


def section_span(lines: list[str], number: str) -> tuple[int, int] | None:
    """Where section ``## <number>. ...`` of a report lies in its ``lines``: (its heading,
    the next section's heading or the end), or None when the report has no such section."""
    start = next((i for i, line in enumerate(lines) if line.startswith(f"## {number}. ")), None)
    if start is None:
        return None
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return start, end


# ------------------------------------------------------------------------ shared pixelworld
def initial_batch(sizes: Sizes, seed: int = 0):
    """One collected batch of the initial controller (zero mean, unit std) on raw pixels."""
    env = PixelWorldEnv(sizes.episodes, seed=seed)
    head = LinearGaussianHead(env.params.n_features, 2)
    policy = make_policy(make_reducer("none", None), head)
    collector = make_collector(env, policy, sizes.episodes * sizes.horizon)
    batch = next(iter(collector)).clone()
    collector.shutdown()
    return batch


def fitted_rwpca(samples) -> ReturnWeightedPCA:
    """rwPCA as after a first refit: fitted on a batch with uniform weights."""
    reducer = ReturnWeightedPCA(n_features=samples.get("observation").shape[1])
    return reducer.fit(samples.get("observation"))
