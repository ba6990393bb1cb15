"""The README's numbers: every generated table matches the committed results it comes from,
and `make train`'s committed metrics are what a fresh run gives."""

import csv
import importlib.util
import sys

import pytest

from tests.support.cli import ROOT, rwdr_train_in_process

_spec = importlib.util.spec_from_file_location(
    "readme_tables", ROOT / "docs" / "results" / "commands" / "readme_tables.py"
)
readme_tables = sys.modules[_spec.name] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(readme_tables)

MAKE_TRAIN_METRICS = ROOT / "docs" / "results" / "make_train" / "metrics.csv"
WALL_TIME = "seconds"


def test_generated_tables_match_the_committed_results():
    text = readme_tables.README.read_text()
    assert "<!-- generated: make_train" in text
    assert readme_tables.main(["--check"]) == 0, "stale: run `make readme-tables`"


def test_check_names_a_stale_block(tmp_path, capsys):
    readme = tmp_path / "README.md"
    fresh = readme_tables.render(readme_tables.README.read_text())
    readme.write_text(fresh.replace("| -721 |", "| -999 |", 1))
    assert readme_tables.main(["--check", "--readme", str(readme)]) == 1
    assert "make_train docs/results/make_train/metrics.csv" in capsys.readouterr().err


def _rows(path):
    with open(path) as file:
        return [{k: v for k, v in row.items() if k != WALL_TIME} for row in csv.DictReader(file)]


@pytest.mark.slow  # one `make train` run, about a minute
def test_make_train_still_gives_the_committed_metrics(tmp_path):
    makefile = (ROOT / "Makefile").read_text()
    args = next(line for line in makefile.splitlines() if line.startswith("TRAIN_ARGS ?="))
    overrides = args.split("?=", 1)[1].split()
    code, stderr = rwdr_train_in_process(
        *overrides, "log.progress=false", f"hydra.run.dir={tmp_path}"
    )
    assert code == 0, stderr[-2000:]
    assert _rows(tmp_path / "metrics.csv") == _rows(MAKE_TRAIN_METRICS), (
        "make train's numbers changed: run `make make-train-results` and commit the table"
    )
