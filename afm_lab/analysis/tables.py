"""Group tables such as the thesis's Table 4.1 (repeated Z-step measurements per B/Q).

``TABLE_4_1_CSV`` is Table 4.1 typed from the thesis: columns ``B/Q, iteration, before,
after, change`` (volts; change = before - after, 1000-cycle averages).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from afm_lab.config.limits import INPUT_FILES
from afm_lab.errors import InputError, InputFileError

TABLE_4_1_CSV = Path(__file__).resolve().parent.parent / "data" / "table_4_1.csv"


def read_group_csv(path: str | Path, value_column: str = "change",
                   label_column: str | None = None, field: str = "csv file") -> dict[str, np.ndarray]:
    """Read a CSV of repeated measurements into ``{label: values}`` (label order kept).

    ``label_column`` defaults to the first column; ``field`` names the option the path
    came from. Raises InputFileError (one line naming ``field`` and the path) for a
    missing, unreadable, binary or oversized file or one without a header or rows, and
    InputError for a missing column or a non-numeric value.
    """
    expected = "a CSV table with a header row"
    data = InputFileError.read_bytes(path, field, expected, INPUT_FILES.max_file_bytes)
    p = Path(path)
    try:
        reader = csv.DictReader(io.StringIO(data.decode("utf-8"), newline=""))
        header = reader.fieldnames or []
        rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputFileError.from_error(field, p, expected, exc) from None
    if not header:
        raise InputFileError(field, p, expected, "the file is empty")
    label_column = label_column or header[0]
    for col in (label_column, value_column):
        if col not in header:
            raise InputError("column", col, f"one of {header}")
    if not rows:
        raise InputFileError(field, p, f"{expected} and at least one data row", "no data rows")
    groups: dict[str, list[float]] = {}
    for i, row in enumerate(rows, start=2):
        raw = row.get(value_column)
        try:
            value = float(raw)  # type: ignore[arg-type]  # None raises TypeError: reported below
        except (TypeError, ValueError):
            raise InputError(f"{p.name} line {i} column {value_column}", raw, "a number") from None
        groups.setdefault(str(row[label_column]).strip(), []).append(value)
    return {k: np.asarray(v) for k, v in groups.items()}
