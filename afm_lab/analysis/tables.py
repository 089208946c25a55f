"""Group tables such as the thesis's Table 4.1 (repeated Z-step measurements per B/Q).

``TABLE_4_1_CSV`` is Table 4.1 typed from the thesis: columns ``B/Q, iteration, before,
after, change`` (volts; change = before - after, 1000-cycle averages).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from afm_lab.errors import InputError

TABLE_4_1_CSV = Path(__file__).resolve().parent.parent / "data" / "table_4_1.csv"


def read_group_csv(path: str | Path, value_column: str = "change",
                   label_column: str | None = None) -> dict[str, np.ndarray]:
    """Read a CSV of repeated measurements into ``{label: values}`` (label order kept).

    ``label_column`` defaults to the first column. Raises InputError (one line) for a
    missing/unreadable file, a missing column or a non-numeric value.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError("csv file", str(p), "an existing file")
    try:
        with p.open(newline="") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError("csv file", str(p), "a readable CSV file", str(exc)) from None
    if not header:
        raise InputError("csv file", str(p), "a header row naming the columns")
    label_column = label_column or header[0]
    for col in (label_column, value_column):
        if col not in header:
            raise InputError("column", col, f"one of {header}")
    if not rows:
        raise InputError("csv file", str(p), "at least one data row")
    groups: dict[str, list[float]] = {}
    for i, row in enumerate(rows, start=2):
        raw = row.get(value_column)
        try:
            value = float(raw)  # type: ignore[arg-type]  # None raises TypeError: reported below
        except (TypeError, ValueError):
            raise InputError(f"{p.name} line {i} column {value_column}", raw, "a number") from None
        groups.setdefault(str(row[label_column]).strip(), []).append(value)
    return {k: np.asarray(v) for k, v in groups.items()}
