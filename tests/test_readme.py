"""The generated tables of README.md and docs/: each matches the committed results it comes from,
and `make train`'s committed metrics are what a fresh run gives."""

import csv
import importlib.util
import re
import sys

import pytest

from tests.support.cli import ROOT, rwdr_train_in_process

_spec = importlib.util.spec_from_file_location(
    "readme_tables", ROOT / "experiments" / "readme_tables.py"
)
readme_tables = sys.modules[_spec.name] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(readme_tables)

MAKE_TRAIN_METRICS = ROOT / "docs" / "results" / "make_train" / "metrics.csv"
WALL_TIME = "seconds"


def test_generated_tables_match_the_committed_results():
    text = readme_tables.README.read_text()
    assert "<!-- generated: make_train" in text
    assert readme_tables.main(["--check"]) == 0, "stale: run `make readme-tables`"


def test_the_pages_under_docs_are_checked_too():
    pages = {p.relative_to(ROOT).as_posix() for p in readme_tables.pages()}
    assert {"README.md", "docs/results/make_train/README.md", "docs/speed.md"} <= pages


def test_every_relative_link_of_the_pages_exists():
    pages = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]
    missing = []
    for page in pages:
        if "runs" in page.relative_to(ROOT).parts:
            continue
        for target in re.findall(r"\]\(([^)\s#]+)(?:#[^)]*)?\)", page.read_text()):
            web = target.startswith(("http://", "https://"))
            if not web and not (page.parent / target).exists():
                missing.append(f"{page.relative_to(ROOT)}: {target}")
    assert not missing


def test_check_names_a_stale_block(tmp_path, capsys):
    readme = tmp_path / "README.md"
    fresh = readme_tables.render(readme_tables.README.read_text())
    readme.write_text(fresh.replace("| -721 |", "| -999 |", 1))
    assert readme_tables.main(["--check", "--readme", str(readme)]) == 1
    assert "make_train docs/results/make_train/metrics.csv" in capsys.readouterr().err


MAKE_TRAIN_SEEDS = ROOT / "docs" / "results" / "make_train" / "seeds"


def _rows(path):
    with open(path) as file:
        return [{k: v for k, v in row.items() if k != WALL_TIME} for row in csv.DictReader(file)]


def test_committed_seed_0_is_trial_0_of_the_committed_seeds():
    """make-train-results writes both runs in one go on one machine: the single run of seed 0 and
    trial 0 of the lockstep run are the same numbers (lockstep = single run, same machine)."""
    seeds = sorted(MAKE_TRAIN_SEEDS.glob("seed=*"))
    assert [s.name for s in seeds] == [f"seed={k}" for k in range(5)]
    assert _rows(MAKE_TRAIN_SEEDS / "seed=0" / "metrics.csv") == _rows(MAKE_TRAIN_METRICS), (
        "the committed make-train runs disagree: run `make make-train-results`"
    )


def test_every_committed_seed_lies_in_its_bands():
    limits = readme_tables.make_train_band_limits(MAKE_TRAIN_SEEDS)
    for low, high, values in limits.values():
        assert all(low <= v <= high for v in values)
        assert low < min(values) or low == 0.0, "a band must widen the seeds' range"


def test_the_prefix_ends_at_the_first_flip_of_n_and_holds_the_rest_to_the_tolerances():
    reference = _rows(MAKE_TRAIN_METRICS)
    rows = [dict(r) for r in reference]
    assert readme_tables.first_flip(rows, reference) is None
    assert readme_tables.prefix_mismatches(rows, reference, None) == []
    flip = 7
    for row in rows[flip:]:  # after a flip of n everything may differ
        row["dims"] = str(int(row["dims"]) + 2)
        row["train_return"] = str(float(row["train_return"]) * 0.8)
    assert readme_tables.first_flip(rows, reference) == flip
    assert readme_tables.prefix_mismatches(rows, reference, flip) == []
    assert readme_tables.prefix_mismatches(rows, reference, None)
    rows[2]["eta"] = str(float(rows[2]["eta"]) * (1 + 5e-6))  # the 6th digit: tolerated
    rows[5]["eval_return"] = str(float(rows[5]["eval_return"]) * (1 + 5e-3))  # noise-free
    assert readme_tables.prefix_mismatches(rows, reference, flip) == []
    rows[3]["kl"] = str(float(rows[3]["kl"]) * (1 + 1e-3))  # the 4th digit of a refit: not
    assert readme_tables.prefix_mismatches(rows, reference, flip) == [
        f"3 kl: {rows[3]['kl']} vs {reference[3]['kl']}"
    ]


@pytest.mark.slow  # one `make train` run, about a minute (two on a loaded machine)
def test_make_train_gives_the_committed_prefix_and_lands_in_the_seeds_bands(tmp_path):
    """What must hold on any CPU (docs/method.md, "Reproducibility across machines"): the rows
    up to the first iteration whose dims differ from the committed run's, within float
    tolerances, reaching past iteration 3; after it, seed 0's late statistics within the
    bands of the committed seeds 0-4. On the machine that made the committed run the flip never
    comes and every row is checked."""
    makefile = (ROOT / "Makefile").read_text()
    args = next(line for line in makefile.splitlines() if line.startswith("TRAIN_ARGS ?="))
    overrides = args.split("?=", 1)[1].split()
    code, stderr = rwdr_train_in_process(
        *overrides, "log.progress=false", f"hydra.run.dir={tmp_path}"
    )
    assert code == 0, stderr[-2000:]
    rows, committed = _rows(tmp_path / "metrics.csv"), _rows(MAKE_TRAIN_METRICS)
    stale = "run `make make-train-results` and commit the results"
    flip = readme_tables.first_flip(rows, committed)
    assert flip is None or flip > readme_tables.MAKE_TRAIN_PREFIX, (
        f"n differs from the committed run's at iteration {flip}: {stale}"
    )
    mismatches = readme_tables.prefix_mismatches(rows, committed, flip)
    assert not mismatches, f"before iteration {flip}: {mismatches[:10]}; {stale}"
    limits = readme_tables.make_train_band_limits(MAKE_TRAIN_SEEDS)
    outside = []
    for band in readme_tables.MAKE_TRAIN_BANDS:
        low, high, _ = limits[band.statistic]
        value = readme_tables.STATISTICS[band.statistic](rows)
        if not low <= value <= high:
            outside.append(f"{band.label}: {value:.4g} outside [{low:.4g}, {high:.4g}]")
    assert not outside, f"first flip of n at iteration {flip}; {outside}"
