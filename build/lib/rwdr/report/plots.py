"""The Fig. 4/5-style figure: return, dims and the primary success rate against iteration."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .common import method_colors, method_linestyles, primary_rate, rate_label, sort_methods
from .metrics import aggregate_curves
from .runs import Run, detect_rates


def figure_panels(
    groups: dict[str, Sequence[Run]], success: str | None = None
) -> list[tuple[str, str]]:
    """(metrics column, axis label) of each panel: return, dims and, when some run recorded
    it, the primary success rate (``success``, default ``primary_rate`` of the runs' rates)."""
    runs = [r for g in groups.values() for r in g]
    if success is None:
        success = primary_rate(detect_rates(runs))
    panels = [("eval_return", "noise-free return"), ("dims", "reduced dimension")]
    column = f"eval_{success}"
    if success and any(np.isfinite(r.column(column)).any() for r in runs):
        panels.append((column, f"noise-free {rate_label(success)}"))
    return panels


def plot_curves(
    groups: dict[str, Sequence[Run]],
    out: Path,
    title: str | None = None,
    success: str | None = None,
) -> list[Path]:
    """Fig. 4/5: noise-free return, reduced dimension and the primary success rate (when
    recorded; ``success``, default ``primary_rate`` of the runs' rates) against iteration,
    mean ± std over runs, one line per method. Writes PNG and PDF."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state (Agg by default)
    from matplotlib.ticker import MaxNLocator

    panels = figure_panels(groups, success)
    fig = Figure(figsize=(5.0 * len(panels), 3.8), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False, sharex=True)[0]
    colors, styles = method_colors(groups), method_linestyles(groups)
    for method in sort_methods(groups):
        runs = groups[method]
        for ax, (column, _) in zip(axes, panels, strict=True):
            curve = aggregate_curves([(r.column("iteration"), r.column(column)) for r in runs])
            if curve.x.size == 0:
                continue
            label = f"{method} (n={curve.runs})"
            sparse = curve.x.size <= 60 and column != "dims"
            ax.plot(
                curve.x,
                curve.mean,
                color=colors[method],
                ls=styles[method],
                label=label,
                lw=1.6,
                marker="o" if sparse else None,
                ms=3,
            )
            ax.fill_between(
                curve.x,
                curve.mean - curve.std,
                curve.mean + curve.std,
                color=colors[method],
                alpha=0.2,
                lw=0,
            )
    for ax, (column, label) in zip(axes, panels, strict=True):
        ax.set_xlabel("iteration")
        ax.set_ylabel(label)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        if column.endswith("_rate"):
            ax.set_ylim(-0.02, 1.02)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=8, frameon=False)
    else:
        axes[0].text(0.5, 0.5, "no evaluated runs", transform=axes[0].transAxes, ha="center")
    fig.suptitle(title or "mean ± std over seeds", fontsize=10)
    paths = [out / "fig_return.png", out / "fig_return.pdf"]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    return paths
