"""Sensor streams as CSV files: one file a stream, one header line, ``t`` first (the dataset directory).

:func:`read_stream` parses one file and validates its rows with the stream model's
:func:`~vanav.streams.validate_rows` (the same checks as every other reader); :func:`write_stream`
writes one atomically, with shortest round-trip float formatting.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vanav.errors import InputError
from vanav.io.atomic import atomic_write
from vanav.streams import StreamSpec, Table, Fault, validate_rows

__all__ = ["read_stream", "write_stream"]


def _not_a_number(cell: str) -> bool:
    """Python's float() also reads ``1_000`` (digit grouping), which no CSV writer means as a number."""
    try:
        float(cell)
    except ValueError:
        return True
    return "_" in cell


def _parse_error_location(path: str, header: list[str], rows: list[list[str]], line_no: list[int]) -> InputError:
    for row, line in zip(rows, line_no):
        for j, cell in enumerate(row):
            if cell.strip() != "" and _not_a_number(cell.strip()):
                return InputError(f"{path}: line {line}, column '{header[j]}': {cell.strip()!r} is not a number")
    return InputError(f"{path}: could not be parsed as numbers")


def read_stream(path: str | os.PathLike, spec: StreamSpec, imu_limits: tuple[float, float] | None = None) -> tuple[Table, list[Fault]]:
    """Read and validate one CSV stream. Returns the table (only the spec's columns) and faults."""
    path = Path(path)
    name = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        what = "a symbolic link to nothing" if os.path.islink(path) else "missing file"
        raise InputError(f"{name}: {what}") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{name}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:  # a directory, a symbolic-link loop, no permission
        raise InputError(f"{name}: cannot be read ({exc.strerror or type(exc).__name__})") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise InputError(f"{name}: empty file (expected a header line: {','.join(spec.required)})")
    header = [h.strip() for h in lines[0].split(",")]
    for col in spec.required:
        if col not in header:
            raise InputError(f"{name}: missing column '{col}' (header has: {','.join(header)})")
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise InputError(f"{name}: column '{dup}' appears twice in the header")
    columns = list(spec.required)
    for group in spec.optional:
        present = [c for c in group if c in header]
        if present and len(present) != len(group):
            missing = next(c for c in group if c not in header)
            raise InputError(f"{name}: missing column '{missing}' (columns {group[0]}..{group[-1]} come together)")
        if present:
            columns.extend(group)

    # Data rows: keep line numbers (1-based, header = line 1) for messages.
    line_no: list[int] = []
    rows: list[list[str]] = []
    ncol = len(header)
    for k, ln in enumerate(lines[1:], start=2):
        if not ln.strip():
            continue
        cells = ln.split(",")
        if len(cells) != ncol:
            raise InputError(f"{name}: line {k}: {len(cells)} fields, but the header has {ncol}")
        rows.append(cells)
        line_no.append(k)
    if not rows:
        raise InputError(f"{name}: no data rows")
    take = [header.index(c) for c in columns]
    raw = np.array(rows, dtype=str)[:, take]
    raw = np.char.strip(raw)
    empty = raw == ""
    raw[empty] = "nan"
    try:
        if np.any(np.char.find(raw, "_") >= 0):
            raise ValueError("digit grouping")
        data = raw.astype(np.float64)
    except ValueError:
        raise _parse_error_location(name, columns, [[r[j] for j in take] for r in rows], line_no) from None
    return validate_rows(spec, columns, data, np.asarray(line_no), name, fault_source=path.name, imu_limits=imu_limits)


def _fmt_column(values: np.ndarray, integer: bool) -> list[str]:
    if integer and np.all(values == np.round(values)):
        return [str(int(v)) for v in values]
    return [repr(float(v)) for v in values]


def write_stream(path: str | os.PathLike, table: Table, spec: StreamSpec | None = None) -> None:
    """Write one stream as CSV, atomically, with shortest round-trip float formatting."""
    integer = set(spec.integer) if spec else set()
    cols = [_fmt_column(table.data[:, j], c in integer) for j, c in enumerate(table.columns)]
    with atomic_write(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(",".join(table.columns) + "\n")
        fh.writelines(",".join(r) + "\n" for r in zip(*cols))
