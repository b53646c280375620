"""The in-memory stream model: what a mission's sensor streams are, independent of any file.

A :class:`Table` is one stream: named float64 columns, ``t`` first, strictly increasing.
:data:`STREAMS` names every stream of a dataset with its columns and the physical checks of its
rows (:class:`StreamSpec`); :func:`validate_rows` applies them, the same for every reader
(CSV files, bags): fatal faults raise :class:`~vanav.errors.InputError` with one line naming
the source, row and column; recoverable ones drop the row and come back as :class:`Fault`
records (the caller warns about them). Nothing here reads or writes a file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from vanav.errors import InputError

__all__ = ["Table", "StreamSpec", "Fault", "STREAMS", "STREAM_NAMES", "TRAJECTORY_COLUMNS", "TRAJECTORY_COV_COLUMNS", "REFERENCE_SIGMA_COLUMNS", "TAG_COV_COLUMNS", "TAG_CORNER_COLUMNS", "DVL_COV_COLUMNS", "QUAT_NORM_TOL", "validate_rows", "out_of_order"]

_POSE6 = ("x", "y", "z", "rx", "ry", "rz")
#: The 21 upper-triangle columns of the 6x6 covariance of ``T_cam^tag`` over
#: ``[dt_x, dt_y, dt_z, dphi_x, dphi_y, dphi_z]`` (translation in the tag frame; rotation as a
#: right perturbation, camera frame), row by row: ``cov_x_x, cov_x_y, ..., cov_rz_rz``.
TAG_COV_COLUMNS = tuple(f"cov_{_POSE6[i]}_{_POSE6[j]}" for i in range(6) for j in range(i, 6))
#: A detected tag's four corners in pixels (``u`` right, ``v`` down, origin at the top-left
#: pixel's centre, as OpenCV's), in AprilTag's order: the tag's own (-s/2, +s/2), (+s/2, +s/2),
#: (+s/2, -s/2), (-s/2, -s/2) in its bundle's x-y plane (``tag_detections.csv``).
TAG_CORNER_COLUMNS = tuple(f"{a}{k}" for k in range(4) for a in "uv")
_V3 = ("vx", "vy", "vz")
#: The 6 upper-triangle columns of a DVL sample's own 3x3 velocity covariance [(m/s)^2], as the A50 reports it.
DVL_COV_COLUMNS = tuple(f"cov_{_V3[i]}_{_V3[j]}" for i in range(3) for j in range(i, 3))
#: The A50's four beams (``dvl.csv``, optional, all or none): ``beam0..beam3`` the DVL's velocity
#: along each beam's unit direction [m/s] (``vanav.models.dvl.A50_BEAMS``), ``beam0_valid..``
#: 1 while that beam has bottom lock.
BEAM_COLUMNS = tuple(f"beam{k}" for k in range(4)) + tuple(f"beam{k}_valid" for k in range(4))
_BEAM_SOFT = tuple((f"beam{k}", f"beam{k}_valid") for k in range(4))

_ERR6 = ("n", "e", "d", "rx", "ry", "rz")
#: The 21 upper-triangle columns, after ``mode`` in ``trajectory.csv``, of the estimate's 6x6
#: covariance of ``[dp_n (NED), dtheta (body)]`` (the NEES's), row by row: ``cov_n_n, ..., cov_rz_rz``.
TRAJECTORY_COV_COLUMNS = tuple(f"cov_{_ERR6[i]}_{_ERR6[j]}" for i in range(6) for j in range(i, 6))

#: A reference's own reported 1-sigma accuracy (optional in ``truth.csv`` and ``rtk.csv``, and what an
#: RTK INS's messages carry): NED position [m], NED velocity [m/s], roll / pitch / yaw angles [rad].
#: Evaluation adds it to the estimate's covariance (:mod:`vanav.evaluate`).
REFERENCE_SIGMA_COLUMNS = (("sn", "se", "sd"), ("svn", "sve", "svd"), ("sroll", "spitch", "syaw"))


class Table:
    """One stream: ``columns`` (``t`` first) over ``data`` of shape ``(N, len(columns))``."""

    __slots__ = ("columns", "data", "_index")

    def __init__(self, columns: Sequence[str], data: np.ndarray):
        self.columns = tuple(columns)
        self.data = np.asarray(data, dtype=np.float64).reshape(-1, len(self.columns))
        self._index = {c: i for i, c in enumerate(self.columns)}
        if self.columns[0] != "t":
            raise ValueError("a stream's first column must be 't'")

    @classmethod
    def from_columns(cls, **cols) -> "Table":
        names = list(cols)
        return cls(names, np.column_stack([np.asarray(cols[n], dtype=float) for n in names]))

    def __len__(self) -> int:
        return self.data.shape[0]

    def __contains__(self, name: str) -> bool:
        return name in self._index

    def __getitem__(self, name: str | Sequence[str]) -> np.ndarray:
        if isinstance(name, str):
            return self.data[:, self._index[name]]
        return self.data[:, [self._index[n] for n in name]]

    @property
    def t(self) -> np.ndarray:
        return self.data[:, 0]

    def mask(self, keep: np.ndarray) -> "Table":
        return Table(self.columns, self.data[keep])

    def between(self, t_start: float = -math.inf, t_end: float = math.inf) -> "Table":
        """Rows with ``t_start <= t < t_end``."""
        return self.mask((self.t >= t_start) & (self.t < t_end))

    def equals(self, other: "Table") -> bool:
        """Exact equality (NaN equal to NaN)."""
        return self.columns == other.columns and np.array_equal(self.data, other.data, equal_nan=True)

    def __repr__(self) -> str:
        span = f"{self.t[0]:.3f}..{self.t[-1]:.3f} s" if len(self) else "empty"
        return f"Table({len(self)} rows, {span}, columns={','.join(self.columns)})"


@dataclass(frozen=True)
class Fault:
    """A recoverable fault: rows dropped from one file for one reason."""

    file: str
    reason: str
    lines: tuple[int, ...]
    unit: str = "line"  # what ``lines`` number: file lines, messages of a topic, rows of a table
    kept: bool = False  # the rows were kept (only a part of them left out, as the reason says)

    def message(self) -> str:
        shown = ", ".join(str(x) for x in self.lines[:8]) + (", ..." if len(self.lines) > 8 else "")
        if self.kept:
            return f"{self.file}: {len(self.lines)} row(s) with {self.reason} ({self.unit} {shown})"
        return f"{self.file}: dropped {len(self.lines)} row(s) with {self.reason} ({self.unit} {shown})"


RowCheck = Callable[[Table], list[tuple[str, np.ndarray]]]


@dataclass(frozen=True)
class StreamSpec:
    """A stream's file name, columns and the physical checks of its rows."""

    name: str
    filename: str
    required: tuple[str, ...]
    optional: tuple[tuple[str, ...], ...] = ()  # groups of optional columns, each all-or-none
    integer: tuple[str, ...] = ()  # written without a decimal point
    quaternion: tuple[str, str, str, str] | None = None
    checks: tuple[tuple[str, Callable[[Table], np.ndarray]], ...] = field(default=())
    # optional groups describing a row's uncertainty (a reference's reported accuracy): an unusable
    # value blanks the group to NaN ("unknown") in its row, counted, and keeps the row
    soft: tuple[tuple[str, ...], ...] = ()
    # columns that order rows of one time stamp (the bundle poses of several cameras and bundles
    # at one instant): a repeated t is allowed when these increase, compared in order
    tiebreak: tuple[str, ...] = ()

    def tie_columns(self, columns) -> np.ndarray | None:
        """The indices of the tiebreak columns present among ``columns`` (None: none)."""
        idx = [list(columns).index(c) for c in self.tiebreak if c in columns]
        return np.asarray(idx) if idx else None


def _not_an_index(tb: Table, name: str) -> np.ndarray:
    if name not in tb:
        return np.zeros(len(tb), bool)
    v = tb[name]
    return (v < 0) | (v != np.round(v)) | (v > 1e6)


def out_of_order(step: np.ndarray, tie: np.ndarray | None) -> np.ndarray:
    """Indices ``i`` where row ``i + 1`` does not come after row ``i``: its time step ``step[i]``
    is negative, or zero without increasing ``tie`` values (``tie``: the spec's tiebreak columns,
    ``(rows, k)``, compared in order; or None)."""
    bad = ~(step > 0)
    if tie is not None and tie.shape[0] > 1:
        tie = tie.reshape(tie.shape[0], -1)
        d = np.diff(tie, axis=0)
        first = np.argmax(d != 0, axis=1)  # the first tiebreak column that differs decides
        later = d[np.arange(d.shape[0]), first] > 0
        bad &= ~((step == 0) & later)
    return np.flatnonzero(bad)


def _vec_norm(tab: Table, cols) -> np.ndarray:
    return np.linalg.norm(tab[list(cols)], axis=1)


def _symmetric(upper: np.ndarray) -> np.ndarray:
    """Symmetric matrices ``(rows, n, n)`` from their upper triangles, row by row ``(rows, n(n+1)/2)``."""
    n = int(round((np.sqrt(8 * upper.shape[1] + 1) - 1) / 2))
    iu = np.triu_indices(n)
    C = np.zeros((upper.shape[0], n, n))
    C[:, iu[0], iu[1]] = upper
    return C + np.swapaxes(np.triu(C, 1), -1, -2)


def _not_positive_definite(tab: Table, upper: tuple[str, ...]) -> np.ndarray:
    """Rows whose covariance (``upper``: its upper triangle, row by row) is not positive definite;
    none where the table has no covariance columns."""
    if upper[0] not in tab or len(tab) == 0:
        return np.zeros(len(tab), dtype=bool)
    C = _symmetric(tab[list(upper)])
    with np.errstate(invalid="ignore", over="ignore"):
        return ~(np.linalg.eigvalsh(C)[:, 0] > 0.0)


def _soft_bad(group: tuple[str, ...], values: np.ndarray) -> tuple[np.ndarray, str]:
    """The rows of a soft group that cannot be used, and what they are called in the fault."""
    if group[0].startswith("beam"):  # one DVL beam: a velocity and its lock flag
        with np.errstate(invalid="ignore"):
            bad = ~np.all(np.isfinite(values), axis=1) | (np.abs(values[:, 0]) > 100.0) | \
                ((values[:, 1] != 0) & (values[:, 1] != 1))
        bad &= ~np.all(np.isnan(values), axis=1)  # both empty: a beam not reported (or left out already)
        return bad, f"a non-finite or impossible {group[0]} (that beam left out; the rows kept)"
    return _unusable_uncertainty(group, values), \
        f"an unusable reported uncertainty in {group[0]}..{group[-1]} (left out as unknown; the rows kept)"


def _unusable_uncertainty(group: tuple[str, ...], values: np.ndarray) -> np.ndarray:
    """Rows whose uncertainty columns cannot be used: not finite, a 1-sigma below 0 or too large
    to square, a covariance (upper triangle) that is not positive semi-definite. A reference's
    covariance may be singular (a 2-D odometry's zeros): it is added to the estimate's, not inverted."""
    with np.errstate(invalid="ignore", over="ignore"):
        bad = ~np.all(np.isfinite(values), axis=1) | np.any(np.abs(values) > 1e100, axis=1)
        if len(group) in (6, 21) and group[0].startswith("cov_"):
            C = _symmetric(np.nan_to_num(values))
            scale = np.maximum(np.max(np.abs(C), axis=(1, 2)), 1e-300)
            bad |= np.linalg.eigvalsh(C)[:, 0] < -1e-9 * scale
        else:
            bad |= np.any(values < 0.0, axis=1)
    return bad


_REFERENCE_SOFT = (*REFERENCE_SIGMA_COLUMNS, TRAJECTORY_COV_COLUMNS)

STREAMS: dict[str, StreamSpec] = {
    "imu": StreamSpec("imu", "imu.csv", ("t", "ax", "ay", "az", "wx", "wy", "wz")),
    "dvl": StreamSpec(
        "dvl", "dvl.csv", ("t", "vx", "vy", "vz", "valid"), optional=(("altitude",), ("fom",), DVL_COV_COLUMNS, BEAM_COLUMNS),
        integer=("valid", *BEAM_COLUMNS[4:]), soft=_BEAM_SOFT,
        checks=(
            ("'valid' not 0 or 1", lambda tb: (tb["valid"] != 0) & (tb["valid"] != 1)),
            ("a speed above 100 m/s (not a DVL reading)", lambda tb: _vec_norm(tb, ("vx", "vy", "vz")) > 100.0),
            # An A50 without bottom lock reports altitude -1; a locked sample must have one >= 0.
            ("a negative altitude while bottom-locked",
             lambda tb: (tb["altitude"] < 0) & (tb["valid"] == 1) if "altitude" in tb else np.zeros(len(tb), bool)),
            ("a covariance that is not positive definite",
             lambda tb: _not_positive_definite(tb, DVL_COV_COLUMNS) & (tb["valid"] == 1)),
        ),
    ),
    "tag_pose": StreamSpec(
        "tag_pose", "tag_pose.csv", ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "n_tags"),
        optional=(TAG_COV_COLUMNS, ("bundle",), ("camera",)), integer=("n_tags", "bundle", "camera"),
        quaternion=("qw", "qx", "qy", "qz"), tiebreak=("camera", "bundle"),
        checks=(
            ("'n_tags' not a whole number >= 0", lambda tb: (tb["n_tags"] < 0) | (tb["n_tags"] != np.round(tb["n_tags"]))),
            ("'bundle' not a whole number in [0, 1e6]", lambda tb: _not_an_index(tb, "bundle")),
            ("'camera' not a whole number in [0, 1e6]", lambda tb: _not_an_index(tb, "camera")),
            ("a camera-tag distance above 1 km", lambda tb: _vec_norm(tb, ("x", "y", "z")) > 1000.0),
            ("a covariance that is not positive definite", lambda tb: _not_positive_definite(tb, TAG_COV_COLUMNS)),
        ),
    ),
    # vanav extension: every detected tag's four corners (the factor graphs' tightly coupled tag
    # factors), one row per tag and frame, corners in the front end's order (see TAG_CORNER_COLUMNS)
    "tag_detections": StreamSpec(
        "tag_detections", "tag_detections.csv", ("t", "id") + TAG_CORNER_COLUMNS, optional=(("camera",),),
        integer=("id", "camera"), tiebreak=("camera", "id"),
        checks=(
            ("'id' not a whole number in [0, 1e6]", lambda tb: _not_an_index(tb, "id")),
            ("'camera' not a whole number in [0, 1e6]", lambda tb: _not_an_index(tb, "camera")),
            ("a corner more than 1e5 px off the image", lambda tb: np.any(np.abs(tb[list(TAG_CORNER_COLUMNS)]) > 1e5, axis=1)),
        ),
    ),
    "gnss": StreamSpec(
        "gnss", "gnss.csv", ("t", "lat_deg", "lon_deg", "alt_m"), optional=(("sigma_m",),),
        checks=(
            ("a latitude outside [-90, 90] deg", lambda tb: np.abs(tb["lat_deg"]) > 90.0),
            ("a longitude outside [-180, 360] deg", lambda tb: (tb["lon_deg"] < -180.0) | (tb["lon_deg"] > 360.0)),
            ("'sigma_m' <= 0", lambda tb: tb["sigma_m"] <= 0 if "sigma_m" in tb else np.zeros(len(tb), bool)),
        ),
    ),
    "position": StreamSpec(
        "position", "position.csv", ("t", "n", "e", "d"), optional=(("sigma_m",),),
        checks=(("'sigma_m' <= 0", lambda tb: tb["sigma_m"] <= 0 if "sigma_m" in tb else np.zeros(len(tb), bool)),),
    ),
    "truth": StreamSpec(
        "truth", "truth.csv", ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz"),
        optional=(("bax", "bay", "baz", "bgx", "bgy", "bgz"), *REFERENCE_SIGMA_COLUMNS, TRAJECTORY_COV_COLUMNS),
        quaternion=("qw", "qx", "qy", "qz"), soft=_REFERENCE_SOFT,
    ),
    # vanav extension: the RTK INS reference as a receiver reports it (noisy, with its reported
    # accuracy), beside the exact truth.
    "rtk": StreamSpec(
        "rtk", "rtk.csv", ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz"),
        optional=REFERENCE_SIGMA_COLUMNS, quaternion=("qw", "qx", "qy", "qz"), soft=REFERENCE_SIGMA_COLUMNS,
    ),
}

#: the columns of ``trajectory.csv``, the one trajectory format every backend writes
#: (:mod:`vanav.trajectory`; here so that the output checks can recognise one without reading it)
TRAJECTORY_COLUMNS = (
    "t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw",
    "bax", "bay", "baz", "bgx", "bgy", "bgz", "sn", "se", "sd", "svn", "sve", "svd", "sroll", "spitch", "syaw", "mode",
)

#: the dataset's streams in their canonical order (``imu`` first, the only required one)
STREAM_NAMES = tuple(STREAMS)

QUAT_NORM_TOL = 0.01  # |norm(q) - 1| above this: not a rotation, the row is dropped




def validate_rows(spec: StreamSpec, columns: Sequence[str], data: np.ndarray, rows: np.ndarray, source: str,
                  fault_source: str | None = None, imu_limits: tuple[float, float] | None = None,
                  row_word: str = "line") -> tuple[Table, list[Fault]]:
    """Check one stream's rows as every reader must: drop (and return as faults) rows with
    non-finite values, quaternions off unit norm, values that fail the spec's physical checks or
    an IMU's sensor range; stop with one line on timestamps that repeat or go backwards.

    ``rows`` numbers the rows for messages (file lines, or message indices in a topic, named by
    ``row_word``); ``source`` names the stream in errors, ``fault_source`` (default ``source``) in
    the fault records.
    """
    columns = list(columns)
    data = np.asarray(data, dtype=np.float64).reshape(-1, len(columns))
    rows = np.asarray(rows)
    n_rows = data.shape[0]
    fault_source = source if fault_source is None else fault_source
    faults: list[Fault] = []

    def drop(bad: np.ndarray, reason: str):
        nonlocal data, rows
        if np.any(bad):
            faults.append(Fault(fault_source, reason, tuple(int(x) for x in rows[bad]), row_word))
            data, rows = data[~bad], rows[~bad]

    soft_cols: list[int] = []
    for group in spec.soft:
        idx = [columns.index(c) for c in group if c in columns]
        if len(idx) != len(group):
            continue
        bad, what = _soft_bad(group, data[:, idx])
        if np.any(bad):
            data = data.copy()
            data[np.ix_(bad, idx)] = np.nan
            faults.append(Fault(fault_source, what, tuple(int(x) for x in rows[bad]), row_word, kept=True))
        soft_cols += idx
    hard = np.setdiff1d(np.arange(len(columns)), soft_cols)
    drop(~np.all(np.isfinite(data[:, hard]), axis=1), "NaN/Inf or empty values")
    if spec.quaternion is not None:
        tab = Table(columns, data)
        drop(np.abs(_vec_norm(tab, spec.quaternion) - 1.0) > QUAT_NORM_TOL, f"a quaternion norm off 1 by more than {QUAT_NORM_TOL}")
    for reason, check in spec.checks:
        drop(np.asarray(check(Table(columns, data)), dtype=bool), reason)
    if imu_limits is not None:
        acc_lim, gyr_lim = imu_limits
        tab = Table(columns, data)
        drop(np.any(np.abs(tab[["ax", "ay", "az"]]) > acc_lim, axis=1), f"specific force beyond the sensor range {acc_lim:g} m/s^2")
        tab = Table(columns, data)
        drop(np.any(np.abs(tab[["wx", "wy", "wz"]]) > gyr_lim, axis=1), f"angular rate beyond the sensor range {gyr_lim:g} rad/s")
    if data.shape[0] == 0:
        why = f"all {n_rows} were dropped: {faults[0].reason}" if faults else "none given"
        raise InputError(f"{source}: no usable data rows ({why})")

    dt = np.diff(data[:, 0])
    idx = spec.tie_columns(columns)
    bad = out_of_order(dt, None if idx is None else data[:, idx])
    if bad.size:
        i = int(bad[0])
        what = "repeats" if dt[i] == 0 else "goes backwards from"
        rule = "timestamps must increase"
        if dt[i] == 0 and idx is not None:  # rows of one instant must be ordered by the tiebreak columns
            names = [columns[j] for j in idx]
            rule += f"; rows of one t, by increasing {', then '.join(names)}"
        raise InputError(
            f"{source}: {row_word} {int(rows[i + 1])}, column 't': {float(data[i + 1, 0])!r} {what} the previous t = {float(data[i, 0])!r} "
            f"({rule})"
        )
    return Table(columns, data), faults
