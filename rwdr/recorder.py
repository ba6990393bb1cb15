"""What a run leaves in its folder: metrics.csv, summary.json and TensorBoard events.

Every write goes through :func:`writing`, so that a full disk (ENOSPC) or any other OSError
names the file it was writing (a buffered write or an fsync raises one that names none).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from rwdr.runfolder import (
    accept_run,
    backup_name,
    copy_aside,
    open_new,
    replace_file,
    set_aside_finished,
)
from rwdr.runlock import verify_held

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


class OutputError(OSError):
    """An OSError while writing a run's output, with the file's name (``filename``)."""


class MetricsFileError(RuntimeError):
    """An existing metrics.csv that a resumed run cannot continue; the message says what is
    wrong with it and what is safe to do (the file is left as it is)."""


@contextlib.contextmanager
def writing(path: Path, *leftovers: Path):
    """Turn an OSError raised in the block into :class:`OutputError` naming ``path``; the
    ``leftovers`` (a half-written ``.tmp``) are removed."""
    try:
        yield
    except OSError as error:
        for leftover in leftovers:
            with contextlib.suppress(OSError):
                leftover.unlink(missing_ok=True)
        if isinstance(error, OutputError):
            raise
        raise OutputError(error.errno, error.strerror or str(error), str(path)) from error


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
    iteration finished after the last checkpoint, or a row a full disk cut short) are dropped,
    the original kept as ``.bak``. A file it cannot continue (empty, other columns, a row that
    is not an iteration) is a :class:`MetricsFileError` and is left untouched.
    """

    def __init__(self, path: Path, success_names: list[str], extra_columns=(), resume_after=None):
        self.path = path
        extra = [f"{split}_{name}" for split in ("train", "eval") for name in success_names]
        self.columns = [*BASE_COLUMNS, *extra, *DIAGNOSTIC_COLUMNS, *extra_columns]
        with writing(path):
            if resume_after is not None and path.exists():
                self._file = self._reopen(resume_after)
            else:
                if os.path.lexists(path):  # a rerun starts over; keep what the earlier one wrote
                    path.replace(backup_name(path))
                self._file = open_new(path, text=True)
                csv.DictWriter(self._file, self.columns).writeheader()
                self._file.flush()
        self._writer = csv.DictWriter(self._file, self.columns, extrasaction="ignore")

    def _unusable(self, what: str) -> MetricsFileError:
        return MetricsFileError(
            f"{self.path} {what}, so the resumed run cannot continue it; it is left as it is: "
            f"move it aside to resume with a metrics.csv of the resumed iterations only, or "
            "run with resume=false to start over (it is then kept as metrics.<time>.csv.bak)"
        )

    def _kept_rows(self, resume_after: int) -> tuple[list[dict], bool]:
        """The rows of iterations 0..k, and whether the file held any other row."""
        try:
            with open(self.path, newline="") as file:
                text = file.read()
        except UnicodeDecodeError:
            raise self._unusable("is not text") from None
        torn = bool(text) and not text.endswith("\n")  # a row a full disk or a kill cut short
        if torn:
            text = text[: text.rfind("\n") + 1]
        reader = csv.DictReader(io.StringIO(text, newline=""))
        try:
            header, rows = reader.fieldnames, list(reader)
        except csv.Error as error:
            raise self._unusable(f"is not CSV ({error})") from None
        if not header:
            raise self._unusable("is empty")
        if header != self.columns:
            missing = [c for c in self.columns if c not in header]
            extra = [c for c in header if c not in self.columns]
            what = ", ".join(
                part
                for part in (
                    f"lacks {', '.join(map(repr, missing[:3]))}" if missing else "",
                    f"has {', '.join(map(repr, extra[:3]))}" if extra else "",
                )
                if part
            )
            raise self._unusable(f"has other columns than this run ({what or 'in another order'})")
        kept = []
        for line, row in enumerate(rows, start=2):
            iteration = row.get("iteration")
            if not (iteration or "").isdigit() or None in row or None in row.values():
                raise self._unusable(f"line {line} is not an iteration's row")
            if int(iteration) <= resume_after:
                kept.append(row)
        # the checkpoint is written after its iteration's row: that row must be there
        if resume_after and not any(int(row["iteration"]) == resume_after for row in kept):
            raise self._unusable(f"lacks the row of iteration {resume_after} (the checkpoint's)")
        return kept, torn or len(kept) != len(rows)

    def _reopen(self, resume_after: int):
        kept, dropped = self._kept_rows(resume_after)
        if dropped:
            copy_aside(self.path)

        def rows(file) -> None:
            writer = csv.DictWriter(file, self.columns)
            writer.writeheader()
            writer.writerows(kept)

        tmp = self.path.with_name(f"{self.path.name}.tmp")
        with writing(tmp, tmp):
            replace_file(self.path, rows)
        return open_new(self.path, text=True, append=True)

    def write(self, row: dict[str, Any]) -> None:
        with writing(self.path):
            self._writer.writerow({k: _cell(row.get(k)) for k in self.columns})
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self) -> None:
        with writing(self.path):
            self._file.close()


def _cell(value):
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def strict_json(value: Any) -> Any:
    """``value`` with every NaN or infinite number (and tensor scalar) as JSON allows it: null
    for a number that is missing or not finite, floats for tensors and numpy scalars."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, (bool, str, int)) or value is None:
        return value
    number = float(value)
    return number if math.isfinite(number) else None


def write_summary(path: Path, summary: dict[str, Any], config: DictConfig) -> None:
    """summary.json, strict JSON (no NaN: null), written to a temporary file first so a kill
    never leaves half of it."""
    verify_held(path.parent)
    payload = {**summary, "config": OmegaConf.to_container(config, resolve=True)}
    tmp = path.with_name(f"{path.name}.tmp")
    with writing(tmp, tmp):
        replace_file(path, json.dumps(strict_json(payload), indent=2, allow_nan=False))


# TensorBoard sections of the metrics columns that are not results (eval_*, train_*)
TAG_SECTIONS = {
    "eta": "reps",
    "sample_kl": "reps",
    "ess": "reps",
    "skipped": "reps",
    "samples": "reps",
    "kl": "controller",
    "kl_fit": "controller",
    "tr_step": "controller",
    "tr_infeasible": "controller",
    "log_det_sigma": "controller",
    "dims": "reducer",
    "seconds": "time",
}
# the results a run is judged by: the hparams plugin's metrics (with the eval/ success rates)
RESULT_TAGS = ("eval/return", "train/return")


def namespaced_scalars(row: dict[str, Any], sections: dict[str, str] | None = None) -> dict:
    """A metrics row as TensorBoard scalars: the results under eval/ and train/ (returns and
    success rates), the dual under reps/, the refit under controller/, the dimension under
    reducer/, the wall time under time/ (``sections`` adds or overrides column -> section)."""
    sections = {**TAG_SECTIONS, **(sections or {})}
    scalars = {}
    for key, value in row.items():
        if key.startswith("eval_"):
            scalars[f"eval/{key.removeprefix('eval_')}"] = value
        elif key.startswith("train_"):
            scalars[f"train/{key.removeprefix('train_')}"] = value
        elif key in sections:
            name = "iteration_seconds" if key == "seconds" else key
            scalars[f"{sections[key]}/{name}"] = value
    return scalars


def run_hparams(config: DictConfig, overrides: list[str]) -> dict[str, Any]:
    """The keys that identify a run (task, reducer, algo, baseline, method, seed) and every key
    the command line set, as TensorBoard hparams (scalars; lists as strings)."""
    flat = flatten(OmegaConf.to_container(config, resolve=True))
    keys = ["task.name", "reducer.name", "algo.name", "baseline.name", "method", "seed"]
    for override in overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        group_choice = f"{key}.name"
        keys.append(group_choice if group_choice in flat else key)
    chosen = {}
    for key in dict.fromkeys(keys):
        if key in flat:
            value = flat[key]
            chosen[key] = value if isinstance(value, (int, float, str, bool)) else str(value)
    return chosen


def open_run_outputs(
    run_dir: Path,
    config: DictConfig,
    success_names: list[str],
    extra_columns=(),
    resumed_at: dict | None = None,
    overrides: list[str] = (),
):
    """metrics.csv and TensorBoard (when ``log.tensorboard``) of one run: (metrics, tensorboard).

    ``resumed_at`` (``{"iteration": k, "env_steps": n}`` of the checkpoint) continues the
    outputs of an earlier attempt: metrics rows past k and TensorBoard events past n are dropped.
    """
    resumed_at = resumed_at or {}
    if not resumed_at:  # a fresh start: an earlier run's summary and checkpoints go first
        with writing(run_dir / "summary.json"):
            set_aside_finished(run_dir)
    metrics = MetricsCSV(
        run_dir / "metrics.csv", success_names, extra_columns, resumed_at.get("iteration")
    )
    if not resumed_at:  # a new run is accepted here; a resumed one once its checkpoint restores
        accept_run(run_dir)
    tensorboard = None
    if config.log.tensorboard:
        purge = resumed_at["env_steps"] + 1 if resumed_at else None
        tensorboard = TensorBoard(
            run_dir / "tensorboard",
            config,
            purge_step=purge,
            hparams=run_hparams(config, list(overrides)),
            metrics=[*RESULT_TAGS, *(f"eval/{name}" for name in success_names)],
        )
    return metrics, tensorboard


def progress_bar(config: DictConfig, description: str, done: int = 0):
    """The job's progress bar on stderr, one tick an iteration (off with ``log.progress``)."""
    from tqdm.auto import tqdm

    return tqdm(
        total=config.iterations,
        initial=done,
        desc=description,
        unit="it",
        disable=not config.log.progress,
        file=sys.stderr,
    )


class TensorBoard:
    """Scalars by section (:func:`namespaced_scalars`), the run's hparams from its start,
    the full config as a table, component images and histograms."""

    def __init__(
        self,
        log_dir: Path,
        config: DictConfig,
        purge_step: int | None = None,
        hparams: dict[str, Any] | None = None,
        metrics: list[str] = RESULT_TAGS,
    ):
        from torch.utils.tensorboard import SummaryWriter
        from torch.utils.tensorboard.summary import hparams as hparams_summaries

        self.log_dir = log_dir
        with writing(log_dir):
            # purge_step: a resumed run hides the events an earlier attempt wrote past its
            # checkpoint
            self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)
            flat = flatten(OmegaConf.to_container(config, resolve=True))
            rows = "\n".join(f"|{k}|{v}|" for k, v in flat.items())
            self.writer.add_text("hyperparameters", f"|parameter|value|\n|-|-|\n{rows}")
            # the hparams plugin's experiment and session start, written first, so that a
            # killed run is listed too; the plugin reads the metrics from this run's scalars
            metric_values = dict.fromkeys(metrics, 0.0)
            experiment, start, self._end = hparams_summaries(hparams or {}, metric_values)
            _mark_identity(experiment)
            file_writer = self.writer._get_file_writer()
            file_writer.add_summary(experiment)
            file_writer.add_summary(start)

    def scalars(self, values: dict[str, float], step: int) -> None:
        with writing(self.log_dir):  # the event writer's thread re-raises its errors here
            for name, value in values.items():
                if value is not None and not (isinstance(value, float) and math.isnan(value)):
                    self.writer.add_scalar(name, value, step)

    def histograms(self, values: dict[str, torch.Tensor], step: int) -> None:
        with writing(self.log_dir):
            for name, value in values.items():
                if value is not None and value.numel() and bool(torch.isfinite(value).all()):
                    self.writer.add_histogram(name, value.detach().double().cpu(), step)

    def components(self, components: torch.Tensor, shape: tuple[int, int], step: int) -> None:
        """The first columns of ``components`` [m, n] as a labelled grid of ``shape`` images,
        one diverging colour scale per component (white 0, red +, blue -, sign kept)."""
        with writing(self.log_dir):
            self.writer.add_image("reducer/components", component_grid(components, shape), step)

    def episode(self, frames, step: int) -> None:
        """Frames [N, H, W, 3] (uint8) of an evaluation episode, as one image grid."""
        with writing(self.log_dir):
            self.writer.add_images("eval/episode", frames, step, dataformats="NHWC")

    def close(self) -> None:
        with writing(self.log_dir):
            self.writer._get_file_writer().add_summary(self._end)
            self.writer.close()


# shown first (and ticked) in the hparams dashboard, which ticks the first five
IDENTITY_HPARAMS = ("algo.name", "method", "reducer.name", "seed", "task.name")


def _mark_identity(experiment) -> None:
    """Flag the keys that tell runs apart (``differs``): the hparams dashboard lists and ticks
    those first, where it would otherwise tick the first five names in alphabetical order."""
    from tensorboard.plugins.hparams import plugin_data_pb2

    metadata = experiment.value[0].metadata.plugin_data
    data = plugin_data_pb2.HParamsPluginData.FromString(metadata.content)
    for info in data.experiment.hparam_infos:
        info.differs = info.name in IDENTITY_HPARAMS
    metadata.content = data.SerializeToString()


def component_grid(components: torch.Tensor, shape: tuple[int, int], scale: int = 6):
    """RGB image [3, H, W] of the components (columns) as ``shape`` images, y up, each scaled
    to its largest |value| (red +, blue -), grey 2-pixel gaps, a row of marks above each image
    that counts its rank (1 mark = the first component, in groups of 5)."""
    images = components.T.reshape(-1, *shape).double().flip(-2)  # [k, h, w], y up
    peak = images.abs().amax(dim=(1, 2), keepdim=True).clamp_min(1e-12)
    v = (images / peak).clamp(-1, 1)
    white = torch.ones(3, 1, 1, dtype=torch.float64)
    red = torch.tensor([0.70, 0.09, 0.17], dtype=torch.float64)[:, None, None]
    blue = torch.tensor([0.13, 0.40, 0.67], dtype=torch.float64)[:, None, None]
    k, h, w = v.shape
    cols = min(k, 4)
    rows = -(-k // cols)
    label = 3 * scale // 2  # the rank marks' strip
    gap = 2
    cell_h, cell_w = h * scale + label, w * scale
    grid = torch.full((3, rows * (cell_h + gap) + gap, cols * (cell_w + gap) + gap), 0.6)
    for i in range(k):
        pos, neg = v[i].clamp(min=0), (-v[i]).clamp(min=0)
        rgb = white - pos * (white - red) - neg * (white - blue)  # [3, h, w]
        rgb = rgb.repeat_interleave(scale, 1).repeat_interleave(scale, 2)
        top = gap + (i // cols) * (cell_h + gap)
        left = gap + (i % cols) * (cell_w + gap)
        grid[:, top : top + label, left : left + cell_w] = 1.0
        for mark in range(i + 1):  # rank marks: short dark bars, 5 to a group
            x = left + 1 + mark * (scale // 2 + 1) + (mark // 5) * scale
            if x + scale // 2 <= left + cell_w:
                grid[:, top + 1 : top + label - 2, x : x + max(scale // 2, 1)] = 0.2
        grid[:, top + label : top + cell_h, left : left + cell_w] = rgb.float()
    return grid
