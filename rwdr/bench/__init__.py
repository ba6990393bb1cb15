"""``python -m rwdr.bench``: how fast rwdr runs the paper's experiments, measured side by side.

``make bench`` runs every item in one process, prints a progress line per item and
writes the tables to ``docs/benchmarks.md``:

1. collection of one pixelworld batch by the TorchRL Collector against a raw batched torch loop;
2. one pixelworld iteration split into collect, dual, reducer fit, policy refit and evaluation;
3. the REPS dual, torch L-BFGS against scipy's L-BFGS-B on the same dual;
4. the rwPCA fit against scikit-learn's PCA;
5. batched pixelworld against Gymnasium's SyncVectorEnv;
6. the wall time of one trial per Fig. 4 method, and the projected time of the whole sweep;
7. the peak memory of pixelworld runs;
8. trials in lockstep: collection and one iteration per trial at K = 1, 5, 10, 20, and the
   measured wall time of the full Fig. 4 sweep;
9. one task=gym iteration on InvertedPendulum-v5 against Gymnasium's SyncVectorEnv stepping
   the same actions (CPU time, wall beside), and where a step's time goes, layer by layer.

The machine is shared and noisy: each comparison runs both sides in turn, ``--repeats`` times,
and reports the medians and their ratio. ``--quick`` shrinks every size (a smoke run whose
numbers mean nothing; the test suite uses it). One torch thread throughout, as a sweep job has.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import platform
import re
import sys
import time
from pathlib import Path

import torch
import torchrl

from rwdr.bench.collection import item_collection
from rwdr.bench.common import (
    FULL,
    QUICK,
    ROOT,
    SUCCESS_KEYS,
    Section,
    Sizes,
    initial_batch,
    pixelworld_config,
    section_span,
    table,
)
from rwdr.bench.dual import item_dual
from rwdr.bench.env import item_env
from rwdr.bench.gym import item_gym
from rwdr.bench.iteration import item_iteration
from rwdr.bench.lockstep import item_lockstep, recorded_sweep, refresh_sweep
from rwdr.bench.memory import item_memory
from rwdr.bench.rwpca import item_rwpca
from rwdr.bench.sweep import item_sweep
from rwdr.refit import episode_batch


# ----------------------------------------------------------------------------------- report
def machine_lines(args, sizes: Sizes) -> list[str]:
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    command = "python -m rwdr.bench " + " ".join(sys.argv[1:]) if sys.argv[1:] else "make bench"
    return [
        f"- Measured {datetime.date.today().isoformat()} with `{command}` "
        f"({'quick smoke sizes: the numbers mean nothing' if args.quick else 'full sizes'}, "
        f"{args.repeats} repeats per side).",
        f"- Machine: {model}, {os.cpu_count()} cores, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}.",
        f"- torch {torch.__version__}, torchrl {torchrl.__version__}, "
        f"{torch.get_num_threads()} torch thread (one per sweep job), device cpu.",
        "- The machine is shared: other jobs may run beside the bench. Each comparison runs "
        "its sides in turn in this one process and reports medians; read the ratios, not "
        f"single times. Load average (1 min) at the start: {args.load[0]:.2f}, at the end: "
        f"{os.getloadavg()[0]:.2f}; training and sweep-worker processes beside it at the start: "
        f"{args.load[1]}.",
        "- **GPU: the `device=cuda` path is unverified on a GPU machine** (none was available "
        "here); every figure below is CPU.",
    ]


def other_training_processes() -> int:
    """How many ``rwdr.train`` processes and sweep workers (joblib) run beside the bench."""
    count = 0
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        with contextlib.suppress(OSError):
            text = cmdline.read_bytes()
            if (b"rwdr.train" in text or b"loky" in text) and cmdline.parent.name != str(
                os.getpid()
            ):
                count += 1
    return count


def summary_table(sections: list[Section]) -> list[str]:
    rows = [[section.title, section.summary] for section in sections]
    return table(["item", "result"], rows)


def render(args, sizes: Sizes, sections: list[Section]) -> str:
    lines = [
        "# Benchmarks",
        "",
        "How fast rwdr runs the experiments of Parisi et al. (IROS 2017) on this machine. "
        "Made by `make bench` (`python -m rwdr.bench`); `python -m rwdr.bench "
        "--quick` is the smoke run the tests use.",
        "",
        *machine_lines(args, sizes),
        "",
        *summary_table(sections),
    ]
    for section in sections:
        lines += ["", f"## {section.title}", "", *section.body]
    return "\n".join(lines) + "\n"


ALL_ITEMS = {1, 2, 3, 4, 5, 6, 7, 8, 9}


def merged(existing: str, sections: list[Section], measured: list[str]) -> str:
    """``existing`` (a full report) with the sections of a partial run (``--items``) put in
    place of their namesakes, each headed by how it was measured, and their summary rows."""
    lines = existing.rstrip("\n").split("\n")
    for section in sections:
        number = section.title.split(".")[0]
        row = f"| {section.title} | {section.summary} |"
        rows = [i for i, line in enumerate(lines) if line.startswith(f"| {number}. ")]
        if rows:
            lines[rows[0]] = row
        else:  # after the summary table's last item row
            last = max(i for i, line in enumerate(lines) if re.match(r"\| \d+\. ", line))
            lines.insert(last + 1, row)
        body = [f"## {section.title}", "", *measured, "", *section.body, ""]
        span = section_span(lines, number)
        if span is not None:
            lines[span[0] : span[1]] = body
        else:
            lines += ["", *body]
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke run")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats per side")
    parser.add_argument("--output", type=Path, default=ROOT / "docs" / "benchmarks.md")
    parser.add_argument(
        "--items",
        type=str,
        default="1,2,3,4,5,6,7,8,9",
        help="comma-separated items to run; a subset updates those items of an existing report",
    )
    parser.add_argument(
        "--sweep-only",
        action="store_true",
        help="rewrite only item 8's Fig. 4 sweep row from docs/results/fig4_lockstep/timing.json",
    )
    args = parser.parse_args(argv)
    if args.sweep_only:
        report = refresh_sweep(args.output.read_text(), recorded_sweep())
        args.output.write_text(report)
        print(f"wrote {args.output} (item 8's sweep row)")
        return report
    sizes = QUICK if args.quick else FULL
    args.repeats = args.repeats or (1 if args.quick else 5)
    items = {int(i) for i in args.items.split(",")}
    args.load = (os.getloadavg()[0], other_training_processes())
    torch.set_num_threads(1)
    start = time.perf_counter()
    cfg = pixelworld_config(sizes)
    sections: list[Section] = []

    def progress(section: Section) -> None:
        sections.append(section)
        item, elapsed = section.title.split(".")[0], time.perf_counter() - start
        print(f"[{item}] {section.summary} ({elapsed:.0f} s)", flush=True)

    samples = episode_batch(initial_batch(sizes), SUCCESS_KEYS, "first").samples
    if 1 in items:
        progress(item_collection(sizes, args.repeats))
    if 2 in items:
        progress(item_iteration(sizes, args.repeats))
    weights = torch.ones(samples.numel(), dtype=torch.float64)
    if 3 in items:
        section, weights = item_dual(samples, cfg, sizes, args.repeats)
        progress(section)
    if 4 in items:
        progress(item_rwpca(samples, weights, args.repeats))
    if 5 in items:
        progress(item_env(sizes, args.repeats))
    if 6 in items:
        progress(item_sweep(sizes))
    if 7 in items:
        progress(item_memory(sizes))
    if 8 in items:
        progress(item_lockstep(samples, sizes, args.repeats))
    if 9 in items:
        progress(item_gym(sizes, args.repeats))
    if items != ALL_ITEMS and args.output.exists() and not args.quick:
        # a partial run updates its items in the full report and leaves the others as they are
        report = merged(args.output.read_text(), sections, machine_lines(args, sizes))
    else:
        report = render(args, sizes, sections)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(report)
    print(f"wrote {args.output}", flush=True)
    return report


if __name__ == "__main__":
    main()
