"""Names, orders, colours and labels of methods and success rates, shared by the report."""

from __future__ import annotations

import re
from collections.abc import Sequence

# Fig. 4's methods in the paper's order; other methods follow alphabetically.
METHOD_ORDER = ("none", "pre_pca", "cmi", "pca", "rwpca", "ddpg")
# Stable colours (matplotlib's tab10), so a method keeps its colour across figures.
_PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
METHOD_COLORS = {
    "none": "#7f7f7f",
    "pre_pca": "#ff7f0e",
    "cmi": "#2ca02c",
    "pca": "#1f77b4",
    "rwpca": "#d62728",
    "ddpg": "#9467bd",
}
# Success rates in a stable order (pixelworld's, then tetherball's); others follow alphabetically.
RATE_ORDER = ("delivery_rate", "coin_rate", "return_rate", "hit_rate", "unstable_rate")
# The default primary success rate (figure panel, IQM column): the first of these found, else
# the first rate found.
PRIMARY_RATES = ("delivery_rate", "return_rate")
UNSTABLE_COLUMNS = ("eval_unstable_rate", "train_unstable_rate")
_EVAL_RATE = re.compile(r"^eval_(\w+_rate)$")
_FINAL_RATE = re.compile(r"^final_eval_(\w+_rate)$")


def final_score_columns(rates: Sequence[str]) -> tuple[str, ...]:
    """final_scores.csv's header: one ``final_eval_<rate>`` column per success rate."""
    return (
        "method",
        "seed",
        "final_eval_return",
        *(f"final_eval_{r}" for r in rates),
        "dims",
        "iterations",
        "env_steps",
        "wall_seconds",
    )


# final_scores.csv's header for a pixelworld sweep
FINAL_SCORE_COLUMNS = final_score_columns(("delivery_rate", "coin_rate"))
DEFAULT_REPS = 2000
DEFAULT_BOOTSTRAP_SEED = 0
_SEED_DIR = re.compile(r"^seed=(-?\d+)$")
_SEEDS_DIR = re.compile(r"^seeds=(\d+)-(\d+)$")  # a trials=K sweep job: seeds a..b in lockstep
DEFAULT_METHOD = "custom"  # rwdr.config's ``method`` when no Fig. 4 preset (``+method=``) is set


class ReportError(Exception):
    """A problem with the input folder, reported on one line with exit status 2."""


def sort_methods(names) -> list[str]:
    """Fig. 4's order for the known methods, then the others alphabetically."""
    names = set(names)
    known = [m for m in METHOD_ORDER if m in names]
    return known + sorted(names - set(METHOD_ORDER))


def sort_rates(names) -> list[str]:
    """The known success rates in RATE_ORDER, then the others alphabetically."""
    names = set(names)
    return [r for r in RATE_ORDER if r in names] + sorted(names - set(RATE_ORDER))


def primary_rate(rates: Sequence[str]) -> str | None:
    """The first of PRIMARY_RATES in ``rates``, else the first rate, else None."""
    for name in PRIMARY_RATES:
        if name in rates:
            return name
    return rates[0] if rates else None


def rate_label(rate: str) -> str:
    """``delivery_rate`` -> ``delivery rate``."""
    return rate.replace("_", " ")


VARIANT_LINESTYLES = ("-", "--", ":", "-.")


def base_method(name: str) -> str | None:
    """The known method a ``<method>_<variant>`` name varies (``rwpca_plain`` -> ``rwpca``)."""
    for method in sorted(METHOD_COLORS, key=len, reverse=True):
        if name.startswith(f"{method}_"):
            return method
    return None


def method_colors(names) -> dict[str, str]:
    """Fixed colours for the known methods and their ``<method>_<variant>`` folders, the
    remaining palette for the others in order."""
    spare = [c for c in _PALETTE if c not in METHOD_COLORS.values()]
    colors = {m: METHOD_COLORS[m] for m in names if m in METHOD_COLORS}
    colors.update({m: METHOD_COLORS[base_method(m)] for m in names if base_method(m)})
    others = sorted(set(names) - set(colors))
    for i, m in enumerate(others):
        colors[m] = spare[i % len(spare)] if spare else _PALETTE[i % len(_PALETTE)]
    return colors


def method_linestyles(names) -> dict[str, str]:
    """Solid lines, except for variants of one method: one style each, in name order."""
    styles = {m: "-" for m in names}
    by_base: dict[str, list[str]] = {}
    for m in sorted(names):
        base = base_method(m)
        if base is not None:
            by_base.setdefault(base, []).append(m)
    for variants in by_base.values():
        for i, m in enumerate(variants):
            styles[m] = VARIANT_LINESTYLES[i % len(VARIANT_LINESTYLES)]
    return styles
