"""Which inputs a run's reducer keeps: for each checkpoint under the given folders, how much of
each real input axis and of each distractor axis the kept components span (the squared norm of
the axis in the kept subspace of the standardised inputs: 1 kept whole, 0 cut), read from the
checkpoint alone.

    .venv/bin/python experiments/kept_axes.py outputs/fig5_context_distractors

The distractors are the last inputs: ``task.context_distractors`` and the pixels of
``task.context_image`` (tetherball's linear context basis), or ``task.distractors.dims`` (the
distractor wrapper). A run of another reducer (none,
cmi) or another context basis is listed without the split.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch


def kept_axes(checkpoint: Path) -> dict:
    state = torch.load(checkpoint, weights_only=True)
    config, reducer = state["config"], state["modules"].get("reducer", {})
    row = {"run": checkpoint.parent, "iteration": state["iteration"], "reducer": None}
    components = reducer.get("inner.components")  # a state dict: PCA and rwPCA
    if components is None or config.get("task.context_features", "linear") != "linear":
        return row
    # the inputs appended after the real ones: tetherball's distractor contexts and image
    # pixels, or the distractor wrapper's features
    image = config.get("task.context_image") or 0
    distractors = (config.get("task.context_distractors") or 0) + image**2
    distractors = distractors or config.get("task.distractors.dims", 0)
    carried = (components.double() ** 2).sum(1)
    real = carried[: carried.numel() - distractors]
    row.update(
        reducer=config.get("reducer.name"),
        inputs=carried.numel(),
        distractors=distractors,
        kept=components.shape[1],
        real_carried=real.sum().item(),
        real_mean=real.mean().item(),
        distractor_mean=carried[real.numel() :].mean().item() if distractors else float("nan"),
    )
    return row


def table(rows: list[dict], root: Path) -> list[str]:
    lines = [
        "| run | iteration | kept of inputs | real axes: mean carried (directions) | "
        "added axes (distractors, pixels): mean carried |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        name = r["run"].relative_to(root).as_posix() if r["run"].is_relative_to(root) else r["run"]
        if r["reducer"] is None:
            lines.append(f"| `{name}` | {r['iteration']} | not a PCA basis | | |")
            continue
        lines.append(
            f"| `{name}` | {r['iteration']} | {r['kept']} of {r['inputs']} | "
            f"{r['real_mean']:.2f} ({r['real_carried']:.1f} of {r['inputs'] - r['distractors']}) | "
            f"{r['distractor_mean']:.2f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    args = parser.parse_args(argv)
    for root in args.folders:
        rows = [kept_axes(p) for p in sorted(root.rglob("checkpoint.pt"))]
        print("\n".join(table(rows, root)))


if __name__ == "__main__":
    main()
