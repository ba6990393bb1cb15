"""What the experiment scripts' ``report`` steps share: reading a run's CSV files and writing a
results folder's ``table.md`` and ``curves.png``."""

from __future__ import annotations

import csv
import math
from pathlib import Path


def read_rows(path: Path) -> list[dict]:
    """A CSV file's rows as dicts (values as strings); [] where the file does not exist yet."""
    return list(csv.DictReader(path.open())) if path.exists() else []


def number(value) -> float:
    """A CSV cell as a float; an empty cell (a column not written that iteration) is NaN."""
    return float(value) if value not in ("", None) else math.nan


def write_table_and_figure(out: Path, lines: list[str], fig) -> None:
    """``out``/table.md from ``lines`` and ``out``/curves.png from ``fig``; the table printed."""
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
