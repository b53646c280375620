"""Sensor streams as CSV files: one file a stream, one header line, ``t`` first (the dataset directory).

:func:`read_stream` parses one file and validates its rows with the stream model's
:func:`~vanav.streams.validate_rows` (the same checks as every other reader); :func:`write_stream`
writes one atomically, with shortest round-trip float formatting.
"""

from __future__ import annotations

import codecs
import io
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vanav.errors import DataWarning, InputError
from vanav.io.atomic import atomic_write
from vanav.io.outputs import regular_file
from vanav.streams import StreamSpec, Table, Fault, out_of_order, validate_rows

__all__ = ["read_stream", "write_stream", "StampClock"]

#: median sample spacing [s] above which an IMU's ``t`` column is taken for nanoseconds
NANOSECOND_SPACING = 1e4


@dataclass
class StampClock:
    """The clock of one dataset's CSV streams. Times are seconds in the files, or integer
    nanoseconds (a ``t_ns`` column, or a ``t`` column the IMU's sample spacing shows to be
    nanoseconds); then ``t0_ns`` (the suite's ``[dataset] t0_ns``, else the first IMU stamp) is
    subtracted and every stream of the dataset is read on that clock."""

    t0_ns: int = 0
    nanoseconds: bool = False
    notes: list = field(default_factory=list)  # what was done, for the caller to report
    span: tuple = (0.0, 0.0)  # the IMU's first and last time [s] on this clock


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


def read_stream(path: str | os.PathLike, spec: StreamSpec, imu_limits: tuple[float, float] | None = None,
                clock: StampClock | None = None) -> tuple[Table, list[Fault]]:
    """Read and validate one CSV stream. Returns the table (only the spec's columns) and faults.

    ``clock`` (shared by the streams of one dataset, the IMU's read first) lets stamps be
    nanoseconds (see :class:`StampClock`); without it ``t`` is seconds.

    A regular file (ASCII, one line a row, no empty cells or blank lines) is parsed straight into
    an array, in memory about its own size again; anything else takes the line-by-line path,
    which also finds the line and column of a malformed cell."""
    path = Path(path)
    name = str(path)
    regular_file(path, name)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        what = "a symbolic link to nothing" if os.path.islink(path) else "missing file"
        raise InputError(f"{name}: {what}") from None
    except OSError as exc:  # a directory, a symbolic-link loop, no permission
        raise InputError(f"{name}: cannot be read ({exc.strerror or type(exc).__name__})") from None
    if raw.startswith(codecs.BOM_UTF8):  # spreadsheets write one; it is not part of the first column's name
        raw = raw[len(codecs.BOM_UTF8):]
        warnings.warn(f"{name}: skipped the UTF-8 byte-order mark at its start", DataWarning, stacklevel=3)
    end = raw.find(b"\n")
    try:
        first = (raw if end < 0 else raw[:end]).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{name}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    names = [h.strip() for h in first.split(",")]
    ns_column = clock is not None and "t_ns" in names and "t" not in names
    if "t_ns" in names and "t" in names:
        warnings.warn(f"{name}: both 't' and 't_ns': the times are read from 't' (seconds); 't_ns' is ignored",
                      DataWarning, stacklevel=3)
    if ns_column:
        first = ",".join("t" if h.strip() == "t_ns" else h for h in first.split(","))
    header, columns = _header(name, first, spec)
    take = [header.index(c) for c in columns]
    data = _fast_parse(raw, end, len(header), take)
    if data is not None:
        rows = np.arange(2, data.shape[0] + 2)
    else:
        data, rows = _parse_lines(name, raw, header, columns, take)
    if clock is not None:
        _to_clock(name, spec, columns, raw, end, take[0], data, rows, ns_column, clock)
    del raw
    return validate_rows(spec, columns, data, rows, name, fault_source=path.name, imu_limits=imu_limits)


def _to_clock(name, spec, columns, raw, end, tcol, data, rows, ns_column, clock: StampClock) -> None:
    """Nanosecond stamps to seconds on the dataset's clock, in place (see :class:`StampClock`)."""
    t = data[:, 0]
    finite = t[np.isfinite(t)]
    spacing = float(np.median(np.diff(finite))) if finite.size > 2 else 0.0
    detected = spec.name == "imu" and not ns_column and spacing > NANOSECOND_SPACING
    if spec.name == "imu":
        clock.nanoseconds = ns_column or detected
    elif ns_column and not clock.nanoseconds:
        raise InputError(f"{name}: column 't_ns' holds nanoseconds, but imu.csv's 't' is seconds: write every "
                         "stream of a dataset on one clock")
    if not (ns_column or clock.nanoseconds):
        return
    # exact integers where the column is written as integers (a float64 holds epoch ns to ~256 ns)
    try:
        exact = _integer_column(raw, end, tcol, rows)
    except OverflowError:
        raise InputError(f"{name}: column '{'t_ns' if ns_column else 't'}': a stamp beyond int64 nanoseconds") from None
    label = "t_ns" if ns_column else "t"
    stamps = exact if exact is not None else t
    step = np.diff(stamps)
    idx = spec.tie_columns(columns)
    back = out_of_order(step, None if idx is None else data[:, idx]) if stamps.size > 1 else np.zeros(0, int)
    if back.size and np.all(np.isfinite(stamps[back[0]:back[0] + 2])):
        i = int(back[0])
        what = "repeats" if step[i] == 0 else "goes backwards from"
        def show(v):
            return str(int(v)) if float(v).is_integer() and abs(v) < 2**63 else repr(float(v))

        raise InputError(f"{name}: line {int(rows[i + 1])}, column '{label}': {show(stamps[i + 1])} {what} the previous "
                         f"{show(stamps[i])} (timestamps must increase)")
    first = exact[0] if exact is not None else int(round(float(finite[0]))) if finite.size else 0
    if not clock.t0_ns:
        clock.t0_ns = int(first)
    elif spec.name == "imu" and abs(int(first) - clock.t0_ns) > 10**15:  # 11.6 days apart: not one clock
        raise InputError(f"{name}: column '{'t_ns' if ns_column else 't'}' starts at {int(first)} ns, far from [dataset] "
                         f"t0_ns = {clock.t0_ns} of the suite: stamps since the epoch, or remove t0_ns from the suite")
    if exact is not None:
        data[:, 0] = (exact - clock.t0_ns).astype(np.float64) * 1e-9
    else:
        data[:, 0] = (t - float(clock.t0_ns)) * 1e-9
    t = data[:, 0]
    if spec.name == "imu":
        clock.span = (float(np.nanmin(t)), float(np.nanmax(t)))
    elif np.any(np.isfinite(t)) and (np.nanmax(t) < clock.span[0] - 60.0 or np.nanmin(t) > clock.span[1] + 60.0):
        raise InputError(f"{name}: column '{'t_ns' if ns_column else 't'}': {np.nanmin(t):.6g}..{np.nanmax(t):.6g} s on "
                         f"imu.csv's nanosecond clock, which spans {clock.span[0]:.6g}..{clock.span[1]:.6g} s: write every "
                         "stream of a dataset on one clock")
    how = "column 't_ns'" if ns_column else f"column 't' (samples {spacing:.3g} apart: nanosecond stamps)"
    clock.notes.append(f"{name}: read {how} as nanoseconds; t = 0 at t0_ns = {clock.t0_ns}")


def _integer_column(raw: bytes, end: int, tcol: int, rows: np.ndarray):
    """The time column as int64 when every data row writes it as a plain integer, else None."""
    try:
        lines = raw[end + 1:].decode("utf-8").splitlines()
    except UnicodeDecodeError:
        return None
    out = []
    for k in np.asarray(rows).tolist():
        cells = lines[k - 2].split(",") if k - 2 < len(lines) else []
        if tcol >= len(cells):
            return None
        c = cells[tcol].strip()
        if not c.lstrip("-").isdigit():
            return None
        out.append(int(c))
    return np.asarray(out, dtype=np.int64)


def _header(name: str, first: str, spec: StreamSpec) -> tuple[list[str], list[str]]:
    """The header's column names and the spec's columns read from the file, checked."""
    if not first.strip():
        raise InputError(f"{name}: empty file (expected a header line: {','.join(spec.required)})")
    header = [h.strip() for h in first.split(",")]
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
    return header, columns


_IRREGULAR = re.compile(rb"\n[ \t\r]*\n|\r|,,|,\n|\n,|_")


def _fast_parse(raw: bytes, end: int, ncol: int, take: list[int]) -> np.ndarray | None:
    """The data rows as an array when the file is regular (see :func:`read_stream`), else None."""
    if end < 0 or not raw.isascii():
        return None
    if end + 1 >= len(raw) or _IRREGULAR.search(raw, end) is not None or raw.endswith(b","):
        return None
    n_rows = raw.count(b"\n", end + 1) + (0 if raw.endswith(b"\n") else 1)
    if raw.count(b",", end + 1) != (ncol - 1) * n_rows:
        return None
    try:
        data = np.loadtxt(io.BytesIO(raw), delimiter=",", skiprows=1, usecols=take, ndmin=2, dtype=np.float64)
    except ValueError:
        return None
    return data if data.shape[0] == n_rows else None


def _parse_lines(name: str, raw: bytes, header: list[str], columns: list[str], take: list[int]):
    """``(data, line numbers)`` line by line: empty cells become NaN (dropped later as faults),
    blank lines are skipped, and a malformed line or cell stops with its line and column."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{name}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    lines = text.splitlines()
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
    cells = np.array(rows, dtype=str)[:, take]
    cells = np.char.strip(cells)
    cells[cells == ""] = "nan"
    try:
        if np.any(np.char.find(cells, "_") >= 0):
            raise ValueError("digit grouping")
        data = cells.astype(np.float64)
    except ValueError:
        raise _parse_error_location(name, columns, [[r[j] for j in take] for r in rows], line_no) from None
    return data, np.asarray(line_no)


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
