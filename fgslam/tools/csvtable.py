"""Validated reading and atomic writing of the dataset format's CSV files.

The reader keeps the line number of every data row so that later checks (time
order, unknown ids) can name the offending line.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam.errors import DatasetError
from fgslam.tools.atomic import write_text

#: column kinds understood by :func:`read_table`
FLOAT, INT, STR = "float", "int", "str"


@dataclass
class Table:
    """Columns of one CSV file.

    Attributes
    ----------
    columns : dict of str to ndarray, each (N,)
        Known columns, converted to their kind (float64, int64 or str).
    extra : dict of str to ndarray, each (N,)
        Unknown columns, kept as text so they can be written back.
    lines : ndarray of int, (N,)
        1-based line number of each row in the file, for error messages.
    name : str
        File name as shown in messages (relative to the dataset folder).
    """

    columns: dict[str, np.ndarray]
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    lines: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    name: str = ""

    def __len__(self) -> int:
        return len(self.lines)

    def fail(self, row: int, message: str) -> DatasetError:
        """Return a :class:`DatasetError` naming the file and line of ``row``."""
        return DatasetError(f"{self.name}: line {int(self.lines[row])}: {message}")


def read_table(path: Path, name: str, kinds: dict[str, str], required: list[str],
               forbidden: dict[str, str] | None = None) -> Table:
    """Read and type-check a CSV file of the dataset format.

    Parameters
    ----------
    path : Path
        File to read.
    name : str
        Name used in error messages.
    kinds : dict
        Known column name -> kind (``FLOAT`` values must be finite, ``INT`` values
        non-negative integers, ``STR`` non-empty text).
    required : list of str
        Columns that must be present.
    forbidden : dict, optional
        Column name -> reason; a column listed here is refused (e.g. ``z_m`` in a
        2D dataset).

    Raises
    ------
    DatasetError
        Naming the file, the line and what was expected.
    """
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM (spreadsheet export) is not part of the header
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{name}: cannot read ({exc.__class__.__name__}: {exc})") from None
    rows: list[tuple[int, list[str]]] = []
    header: list[str] | None = None
    header_line = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        cells = [c.strip() for c in next(csv.reader([raw]))]
        if header is None:
            header, header_line = cells, lineno
            continue
        if len(cells) != len(header):
            raise DatasetError(f"{name}: line {lineno}: expected {len(header)} comma-separated values "
                               f"(as in the header on line {header_line}), got {len(cells)}")
        rows.append((lineno, cells))
    if header is None:
        raise DatasetError(f"{name}: empty file, expected a header row with columns {', '.join(required)}")
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise DatasetError(f"{name}: line {header_line}: column '{dup}' appears twice in the header")
    for col, reason in (forbidden or {}).items():
        if col in header:
            raise DatasetError(f"{name}: line {header_line}: column '{col}' not allowed: {reason}")
    missing = [c for c in required if c not in header]
    if missing:
        raise DatasetError(f"{name}: line {header_line}: missing column '{missing[0]}' "
                           f"(expected columns {', '.join(required)})")
    if not rows:
        raise DatasetError(f"{name}: no data rows after the header, expected at least one")
    lines = np.array([ln for ln, _ in rows], dtype=np.int64)
    columns: dict[str, np.ndarray] = {}
    extra: dict[str, np.ndarray] = {}
    for j, col in enumerate(header):
        values = [cells[j] for _, cells in rows]
        kind = kinds.get(col)
        if kind is None:
            extra[col] = np.array(values, dtype=object)
        else:
            columns[col] = _convert(values, kind, col, name, lines)
    return Table(columns=columns, extra=extra, lines=lines, name=name)


def _convert(values: list[str], kind: str, col: str, name: str, lines: np.ndarray) -> np.ndarray:
    if kind == STR:
        for i, v in enumerate(values):
            if not v:
                raise DatasetError(f"{name}: line {lines[i]}: column '{col}' is empty, expected an id")
        return np.array(values, dtype=object)
    out = np.empty(len(values), dtype=np.float64 if kind == FLOAT else np.int64)
    for i, v in enumerate(values):
        try:
            x = float(v)
        except ValueError:
            expected = "a number" if kind == FLOAT else "a non-negative integer"
            raise DatasetError(f"{name}: line {lines[i]}: column '{col}' = '{v}', expected {expected}") from None
        if not math.isfinite(x):
            raise DatasetError(f"{name}: line {lines[i]}: column '{col}' = '{v}', expected a finite number")
        if kind == INT:
            if x != int(x) or x < 0:
                raise DatasetError(f"{name}: line {lines[i]}: column '{col}' = '{v}', "
                                   "expected a non-negative integer")
            out[i] = int(x)
        else:
            out[i] = x
    return out


def format_value(x: object) -> str:
    """Shortest text that reads back to the same value (floats round-trip exactly)."""
    if isinstance(x, (float, np.floating)):
        return repr(float(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return str(x)


def write_table(path: str | os.PathLike, columns: dict[str, np.ndarray], comment: str | None = None) -> None:
    """Write columns (all of equal length) as a CSV file, atomically."""
    names = list(columns)
    n = len(next(iter(columns.values()))) if columns else 0
    buf = io.StringIO()
    if comment:
        for line in comment.splitlines():
            buf.write(f"# {line}\n")
    buf.write(",".join(names) + "\n")
    cols = [np.asarray(columns[c]) for c in names]
    fmt = [_column_formatter(c) for c in cols]
    for i in range(n):
        buf.write(",".join(f(c[i]) for f, c in zip(fmt, cols)) + "\n")
    write_text(path, buf.getvalue())


def _column_formatter(col: np.ndarray):
    if col.dtype.kind == "f":
        return lambda v: repr(float(v))
    if col.dtype.kind in "iu":
        return lambda v: str(int(v))
    return lambda v: _quote(str(v))


def _quote(text: str) -> str:
    if any(ch in text for ch in ',"\n'):
        return '"' + text.replace('"', '""') + '"'
    return text
