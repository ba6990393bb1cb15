"""One table of the dimension-rule runs under docs/results/dims_rules/runs/ (or another root).

Reads ``<root>/<rule>/<task>[+<suffix>]/seed=<s>/metrics.csv`` (and ``summary.json``) as written by
``experiments/run_dims_rules.sh`` and prints, per task and rule, over the seeds:

- final eval return (noise-free; mean and worst seed); for regulators also the LQR optimum on
  the same evaluation start states and the worst final/optimum ratio (the goal: <= 1.4);
- worst batch after iteration 10: max over iterations i > 10 of train_return[i] / best
  train_return before i (returns are negative: the goal is <= 3), worst seed; regulators and
  pixelworld only;
- dims: final (mean over seeds) and the range over all refits and seeds;
- max controller KL over all refits and seeds, and the number of infeasible trust-region
  refits (all seeds together);
- pixelworld: final noise-free delivery rate (mean, min); tetherball: start and final
  noise-free success rate.

Then, for pixelworld, the mean noise-free delivery over the seeds at each evaluation and the
mean log det Sigma at the last, with the Fig. 4 run of ``threshold`` (the default, same 20 seeds
and protocol, ``FIG4_THRESHOLD``) as the first row.

    .venv/bin/python experiments/dims_rules_table.py [ROOT] [--out FILE] [--seeds A-B]

``--seeds A-B`` takes only the trials of seeds A to B (the rules tried on a few seeds first, next
to the others' same seeds).
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
from pathlib import Path

EVAL_SEED_OFFSET = 1_000_003  # rwdr.builders.EVAL_SEED_OFFSET
FIG4_THRESHOLD = Path("docs/results/fig4_lockstep/runs/rwpca/seeds=0-19")
DELIVERY_AT = (10, 20, 30, 40, 45, 50)  # the pixelworld evaluations shown
RULE_ORDER = [
    "threshold",
    "controller",
    "monotone",
    "hysteresis",
    "gradual",
    "share",
    "union",
    "union_refit",
    "union+full",
]


def number(value: str) -> float:
    return float(value) if value not in ("", None) else math.nan


def lqr_optimum(config: dict, seed: int, evaluation: int) -> float:
    """The finite-horizon LQR controller on the start states of the run's ``evaluation``-th
    evaluation (1: the start's), as tests/test_train.py's oracle (the same for every rule)."""
    from rwdr.envs.lqr import LQRParams

    params = LQRParams.from_mapping(config["task"])
    return _lqr_optimum(params, config["eval"]["episodes"], seed, evaluation)


@functools.cache
def _lqr_optimum(params, episodes: int, seed: int, evaluation: int) -> float:
    from rwdr.envs.lqr import optimal_return

    return optimal_return(params, episodes, seed + EVAL_SEED_OFFSET, evaluation)


def rule_key(rule: str):
    base = rule.split("@")[0]
    return (RULE_ORDER.index(base) if base in RULE_ORDER else len(RULE_ORDER), rule)


def trial_stats(folder: Path) -> dict:
    rows = list(csv.DictReader((folder / "metrics.csv").open()))
    summary = json.loads((folder / "summary.json").read_text())
    config = summary["config"]
    refits = [r for r in rows if r["iteration"] != "0"]
    train = [number(r["train_return"]) for r in refits]
    evaluated = [r for r in rows if r["eval_return"] != ""]
    worst = math.nan
    if all(t < 0 for t in train):
        ratios = [train[i] / max(train[:i]) for i in range(10, len(train))]
        worst = max(ratios) if ratios else math.nan
    dims = [int(float(r["dims"])) for r in refits]
    kls = [number(r["kl"]) for r in refits if r["kl"] != ""]
    stats = {
        "final_eval": number(evaluated[-1]["eval_return"]),
        "start_eval": number(evaluated[0]["eval_return"]),
        "worst_ratio": worst,
        "final_dims": dims[-1],
        "min_dims": min(dims),
        "max_dims": max(dims),
        "max_kl": max((k for k in kls if not math.isnan(k)), default=math.nan),
        "infeasible": sum(
            int(number(r["tr_infeasible"]) or 0) for r in refits if r["tr_infeasible"] != ""
        ),
        "iterations": len(refits),
    }
    task = config["task"]["name"]
    if task == "lqr":
        optimum = lqr_optimum(config, config["seed"], len(evaluated))
        stats["optimum"] = optimum
        stats["optimum_ratio"] = stats["final_eval"] / optimum
    for key in ("eval_delivery_rate", "eval_success_rate", "eval_return_rate"):
        if key in evaluated[-1] and evaluated[-1][key] != "":
            stats["final_rate"] = number(evaluated[-1][key])
            stats["start_rate"] = number(evaluated[0][key])
            stats["rate_name"] = key
            break
    return stats


def fmt(value: float, digits: int = 2) -> str:
    return (
        "-"
        if value is None or (isinstance(value, float) and math.isnan(value))
        else (f"{value:.{digits}f}")
    )


def seed_of(folder: Path) -> int:
    return int(folder.name.split("=")[1])


def table(root: Path, seeds: range | None = None) -> str:
    runs: dict[str, dict[str, list[dict]]] = {}
    for folder in sorted(root.glob("*/*/seed=*")):
        if not (folder / "summary.json").exists():
            continue
        if seeds is not None and seed_of(folder) not in seeds:
            continue
        # <task>+<suffix>/: more seeds of the same task (run_dims_rules.sh SUFFIX=...)
        rule, task = folder.parent.parent.name, folder.parent.name.split("+")[0]
        runs.setdefault(task, {}).setdefault(rule, []).append(trial_stats(folder))

    lines = []
    which = "" if seeds is None else f" (seeds {seeds.start}-{seeds.stop - 1})"
    for task in sorted(runs):
        lines += [f"### {task}{which}", ""]
        header = (
            "| rule | seeds | iters | final eval return (mean; worst) | LQR optimum | worst "
            "final/optimum | worst batch after it. 10 / best so far | final dims (mean) | dims "
            "range | max KL | infeasible refits | final rate (mean; min) | start rate |"
        )
        lines += [header, "|" + "---|" * 13]
        for rule in sorted(runs[task], key=rule_key):
            trials = runs[task][rule]
            finals = [t["final_eval"] for t in trials]
            optimum = [t.get("optimum", math.nan) for t in trials]
            ratios = [t.get("optimum_ratio", math.nan) for t in trials]
            rates = [t.get("final_rate", math.nan) for t in trials]
            starts = [t.get("start_rate", math.nan) for t in trials]
            mean = sum(finals) / len(finals)
            lines.append(
                "| "
                + " | ".join(
                    [
                        rule,
                        str(len(trials)),
                        str(trials[0]["iterations"]),
                        f"{fmt(mean)}; {fmt(min(finals))}",
                        fmt(sum(optimum) / len(optimum)),
                        fmt(max(ratios)),
                        fmt(max(t["worst_ratio"] for t in trials)),
                        fmt(sum(t["final_dims"] for t in trials) / len(trials), 1),
                        f"{min(t['min_dims'] for t in trials)}-"
                        f"{max(t['max_dims'] for t in trials)}",
                        fmt(max(t["max_kl"] for t in trials)),
                        str(sum(t["infeasible"] for t in trials)),
                        f"{fmt(sum(rates) / len(rates), 3)}; {fmt(min(rates), 3)}",
                        fmt(sum(starts) / len(starts), 3),
                    ]
                )
                + " |"
            )
        lines.append("")
    return "\n".join(lines)


def delivery_rows(folders: list[Path]) -> dict[int, list[float]]:
    """iteration -> the noise-free delivery rates of ``folders``' trials there; key 0 holds
    their log det Sigma at the last iteration."""
    rates: dict[int, list[float]] = {}
    for folder in folders:
        rows = list(csv.DictReader((folder / "metrics.csv").open()))
        for row in rows:
            if row["eval_delivery_rate"] != "" and int(row["iteration"]) in DELIVERY_AT:
                rates.setdefault(int(row["iteration"]), []).append(
                    number(row["eval_delivery_rate"])
                )
        rates.setdefault(0, []).append(number(rows[-1]["log_det_sigma"]))
    return rates


def pixelworld_trials(root: Path, baseline: str) -> dict[str, list[Path]]:
    """rule -> its finished pixelworld trial folders (``<rule>/pixelworld*/seed=*``, more seeds
    in ``pixelworld+<suffix>``), the Fig. 4 threshold run first under the name ``baseline``."""
    groups = {baseline: sorted(FIG4_THRESHOLD.glob("seed=*"))}
    for folder in sorted(root.glob("*/pixelworld*/seed=*")):
        if (folder / "summary.json").exists():
            groups.setdefault(folder.parent.parent.name, []).append(folder)
    return groups


def delivery_table(root: Path, seeds: range | None = None) -> str:
    """Pixelworld: mean noise-free delivery by evaluation, the Fig. 4 threshold run first."""
    baseline = "threshold (Fig. 4)"
    groups = pixelworld_trials(root, baseline)
    if seeds is not None:
        groups = {k: [f for f in v if seed_of(f) in seeds] for k, v in groups.items()}
    which = "" if seeds is None else f" (seeds {seeds.start}-{seeds.stop - 1})"
    header = " | ".join(str(i) for i in DELIVERY_AT)
    lines = [
        f"### pixelworld: mean noise-free delivery by evaluation{which}",
        "",
        f"| rule | seeds | {header} | log det Sigma at {DELIVERY_AT[-1]} |",
        "|---|---:|" + "---:|" * (len(DELIVERY_AT) + 1),
    ]
    for rule, folders in sorted(
        groups.items(), key=lambda item: (item[0] != baseline, rule_key(item[0]))
    ):
        if not folders:
            continue
        rates = delivery_rows(folders)
        means = [
            fmt(sum(rates.get(i, [])) / len(rates[i]), 3) if rates.get(i) else "-"
            for i in (*DELIVERY_AT, 0)
        ]
        means[-1] = fmt(sum(rates[0]) / len(rates[0]), 1)
        lines.append(f"| {rule} | {len(folders)} | " + " | ".join(means) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", nargs="?", default="docs/results/dims_rules/runs")
    parser.add_argument("--out", help="also write the table to this file")
    parser.add_argument("--seeds", help="A-B: only the trials of seeds A to B")
    args = parser.parse_args()
    seeds = None
    if args.seeds:
        first, last = (int(x) for x in args.seeds.split("-"))
        seeds = range(first, last + 1)
    root = Path(args.root)
    text = table(root, seeds) + "\n" + delivery_table(root, seeds)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
