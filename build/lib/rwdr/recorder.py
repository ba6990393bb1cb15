"""What a run leaves in its folder: metrics.csv, summary.json and TensorBoard events."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

# Columns every run writes, in this order; task success rates and diagnostics follow.
BASE_COLUMNS = (
    "iteration",
    "env_steps",
    "episodes",
    "train_return",
    "eval_return",
    "dims",
    "eta",
    "kl",
    "seconds",
)
DIAGNOSTIC_COLUMNS = (
    "sample_kl",
    "ess",
    "skipped",
    "eval_return_std",
    "kl_fit",  # KL(new || old) of the plain weighted-ML refit, before the trust region
    "tr_step",  # the trust region's step alpha (1: the plain refit)
    "tr_infeasible",  # 1: even alpha = 0 broke the bound (the new basis lost the old map)
    "log_det_sigma",  # log det Sigma of the controller after the refit (entropy up to constants)
)


def flatten(config: dict, prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b": value}; lists become strings (TensorBoard hparams need scalars)."""
    out = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value if isinstance(value, int | float | str | bool) else str(value)
    return out


class MetricsCSV:
    """One row per iteration, flushed at once so a killed run keeps every finished iteration.

    A new run moves an existing file aside (``metrics.<time>.csv.bak``). A resumed run
    (``resume_after=k``) keeps the rows of iterations 1..k and appends to them; rows past k (an
    iteration finished after the last checkpoint) are dropped, the original kept as ``.bak``.
    """

    def __init__(self, path: Path, success_names: list[str], extra_columns=(), resume_after=None):
        self.path = path
        extra = [f"{split}_{name}" for split in ("train", "eval") for name in success_names]
        self.columns = [*BASE_COLUMNS, *extra, *DIAGNOSTIC_COLUMNS, *extra_columns]
        if resume_after is not None and path.exists():
            self._file = self._reopen(resume_after)
        else:
            if path.exists():  # a rerun starts over; keep what the earlier attempt wrote
                path.replace(self._backup_name())
            self._file = open(path, "w", newline="")  # noqa: SIM115  (kept open for the run)
            csv.DictWriter(self._file, self.columns).writeheader()
            self._file.flush()
        self._writer = csv.DictWriter(self._file, self.columns, extrasaction="ignore")

    def _backup_name(self) -> Path:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        return self.path.with_name(f"{self.path.stem}.{stamp}.csv.bak")

    def _reopen(self, resume_after: int):
        with open(self.path, newline="") as file:
            reader = csv.DictReader(file)
            header, rows = reader.fieldnames, list(reader)
        if header != self.columns:
            raise ValueError(
                f"{self.path}: columns {header} differ from this run's {self.columns}; "
                "resume with the same config"
            )
        kept = [row for row in rows if int(row["iteration"]) <= resume_after]
        if len(kept) != len(rows):
            shutil.copy2(self.path, self._backup_name())
        tmp = self.path.with_name(f"{self.path.name}.tmp")
        with open(tmp, "w", newline="") as file:
            writer = csv.DictWriter(file, self.columns)
            writer.writeheader()
            writer.writerows(kept)
            file.flush()
            os.fsync(file.fileno())
        tmp.replace(self.path)
        return open(self.path, "a", newline="")  # noqa: SIM115  (kept open for the run)

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow({k: _cell(row.get(k)) for k in self.columns})
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


def _cell(value):
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def write_summary(path: Path, summary: dict[str, Any], config: DictConfig) -> None:
    """summary.json, written to a temporary file first so a kill never leaves half of it."""
    payload = {**summary, "config": OmegaConf.to_container(config, resolve=True)}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float))
    tmp.replace(path)


def namespaced_scalars(row: dict[str, Any], train_keys) -> dict[str, Any]:
    """A metrics row as TensorBoard scalars: ``train_keys`` under train/, eval_* under eval/,
    the iteration's wall time under time/."""
    scalars = {f"train/{k.removeprefix('train_')}": row[k] for k in train_keys if k in row}
    scalars.update(
        {f"eval/{k.removeprefix('eval_')}": v for k, v in row.items() if k.startswith("eval_")}
    )
    scalars["time/iteration_seconds"] = row["seconds"]
    return scalars


def open_run_outputs(
    run_dir: Path,
    config: DictConfig,
    success_names: list[str],
    description: str,
    extra_columns=(),
    resumed_at: dict | None = None,
):
    """metrics.csv, TensorBoard (when ``log.tensorboard``) and the progress bar of one run.

    ``resumed_at`` (``{"iteration": k, "env_steps": n}`` of the checkpoint) continues the
    outputs of an earlier attempt: metrics rows past k and TensorBoard events past n are dropped.
    """
    from tqdm.auto import tqdm

    resumed_at = resumed_at or {}
    metrics = MetricsCSV(
        run_dir / "metrics.csv", success_names, extra_columns, resumed_at.get("iteration")
    )
    tensorboard = None
    if config.log.tensorboard:
        purge = resumed_at["env_steps"] + 1 if resumed_at else None
        tensorboard = TensorBoard(run_dir / "tensorboard", config, purge_step=purge)
    progress = tqdm(
        total=config.iterations,
        initial=resumed_at.get("iteration", 0),
        desc=description,
        unit="it",
        disable=not config.log.progress,
        file=sys.stderr,
    )
    return metrics, tensorboard, progress


class TensorBoard:
    """Scalars under train/, eval/, time/; hyperparameters as a table; components as images."""

    def __init__(self, log_dir: Path, config: DictConfig, purge_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        # purge_step: a resumed run hides the events an earlier attempt wrote past its checkpoint
        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)
        flat = flatten(OmegaConf.to_container(config, resolve=True))
        rows = "\n".join(f"|{k}|{v}|" for k, v in flat.items())
        self.writer.add_text("hyperparameters", f"|parameter|value|\n|-|-|\n{rows}")
        self._hparams = flat

    def scalars(self, values: dict[str, float], step: int) -> None:
        for name, value in values.items():
            if value is not None and not (isinstance(value, float) and math.isnan(value)):
                self.writer.add_scalar(name, value, step)

    def components(self, components: torch.Tensor, shape: tuple[int, int], step: int) -> None:
        """Columns of ``components`` [m, n] as images of ``shape``, each scaled to [0, 1]."""
        images = components.T.reshape(-1, 1, *shape).float()
        low = images.amin(dim=(1, 2, 3), keepdim=True)
        high = images.amax(dim=(1, 2, 3), keepdim=True)
        images = (images - low) / (high - low).clamp_min(1e-12)
        self.writer.add_images("reducer/components", images.flip(-2), step)  # y up

    def close(self, final: dict[str, float]) -> None:
        metrics = {f"hparam/{k}": v for k, v in final.items() if v is not None}
        self.writer.add_hparams(self._hparams, metrics, run_name=".")
        self.writer.close()
