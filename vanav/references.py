"""What ``vanav eval`` compares: an estimate and a reference from any of the files users have.

A *source* is a path, optionally ``PATH:TOPIC`` for a bag topic:

* a vanav ``trajectory.csv`` (or the folder holding it) -- with its covariance;
* a dataset directory or a ``truth.csv`` (``t,n,e,d,vn,ve,vd,qw,qx,qy,qz``);
* a TUM file (``t x y z qx qy qz qw``; vanav writes NED positions, ``frames="enu"`` reads ENU/FLU);
* a bag topic: ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or
  ``PoseWithCovarianceStamped`` (axes by frame name or ``frames``), ``sensor_msgs/NavSatFix``
  (position only, NED about the suite's ``[site]`` origin).

Each source comes with its clock: ``t0_ns`` when its times are known on the epoch clock (TUM files
and bags are; a trajectory.csv by the trajectory.tum beside it; truth.csv by its suite's
``[dataset] t0_ns``), else ``None`` (then both are taken to share one clock).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from vanav.errors import InputError
from vanav.io import is_bag, read_stream
from vanav.errors import DataWarning
from vanav.streams import STREAMS, TRAJECTORY_COLUMNS, StreamSpec, Table, validate_rows
from vanav.trajectory import Trajectory, load_trajectory

__all__ = ["load_source", "as_trajectory", "as_reference", "on_clock", "shifted"]

_REF_COLUMNS = ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz")
_TUM_SPEC = StreamSpec("tum", "", ("t", "n", "e", "d", "qw", "qx", "qy", "qz"), quaternion=("qw", "qx", "qy", "qz"))


def _split_topic(spec: str) -> tuple[Path, str | None]:
    """``PATH:TOPIC`` -> (PATH, TOPIC) when PATH is a bag; else (spec, None)."""
    if ":/" in spec:
        head, _, topic = spec.rpartition(":/")
        if os.path.exists(head) and is_bag(head):
            return Path(head), "/" + topic
    return Path(spec), None


def _tum(path: Path, frames: str) -> Table:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy's own words about an empty file: ours below
        try:
            data = np.loadtxt(path, comments="#", ndmin=2)
        except (ValueError, OSError) as exc:
            raise InputError(f"{path}: not a TUM file of 't x y z qx qy qz qw' rows ({exc})") from None
    if data.size == 0:
        raise InputError(f"{path}: empty (a TUM file has rows of t x y z qx qy qz qw)")
    if data.shape[1] != 8:
        raise InputError(f"{path}: not a TUM file ({data.shape[1]} columns; TUM has t x y z qx qy qz qw)")
    t, p, q = data[:, 0], data[:, 1:4], np.column_stack([data[:, 7], data[:, 4:7]])
    if t.size > 2 and np.median(np.diff(t)) > 1e4:  # nanosecond stamps, as some tools write them
        warnings.warn(f"{path}: times {np.median(np.diff(t)):.3g} apart: read as nanoseconds", DataWarning, stacklevel=3)
        t = t * 1e-9
    if np.any(np.diff(t) <= 0):
        raise InputError(f"{path}: line {int(np.flatnonzero(np.diff(t) <= 0)[0]) + 2}: timestamps must increase")
    if frames == "enu":
        from vanav.io.bagread import ros_to_ned

        p, q, _ = ros_to_ned(p, q, "enu", "flu")
    data = np.column_stack([t, p, q])
    tab, faults = validate_rows(_TUM_SPEC, ("t", "n", "e", "d", "qw", "qx", "qy", "qz"), data, np.arange(1, t.size + 1),
                                str(path), row_word="line")
    for f in faults:
        warnings.warn(f.message(), DataWarning, stacklevel=3)
    t, p = tab.t, tab[["n", "e", "d"]]
    q = tab[["qw", "qx", "qy", "qz"]]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    if t.size < 2:  # no velocity from one pose
        return Table(("t", "n", "e", "d", "qw", "qx", "qy", "qz"), np.column_stack([t, p, q]))
    v = np.column_stack([np.gradient(p[:, i], t) for i in range(3)])  # velocity: the poses' central differences
    return Table(_REF_COLUMNS, np.column_stack([t, p, v, q]))


def _trajectory_t0(folder: Path, tr: Trajectory) -> int | None:
    """The epoch time of a trajectory.csv's ``t = 0``, from the trajectory.tum vanav wrote beside it
    (said in a warning when that file cannot give it: the trajectory's clock is then its own)."""
    tum = folder / "trajectory.tum"
    if not tum.is_file():
        return None
    try:
        with open(tum, encoding="utf-8") as fh:
            first = fh.readline().split()
        t_abs = float(first[0])
        if len(first) != 8 or not np.isfinite(t_abs):
            raise ValueError
    except (ValueError, IndexError, OSError, UnicodeDecodeError):
        warnings.warn(f"{tum}: not a TUM file: the clock of {folder / 'trajectory.csv'} is taken as the reference's",
                      DataWarning, stacklevel=3)
        return None
    ok = np.flatnonzero(np.asarray(tr.mode) != "invalid")
    t_first = float(tr.t[ok[0]]) if ok.size else float(tr.t[0])
    return int(round((t_abs - t_first) * 1e9))


def load_source(spec: str, frames: str = "auto", suite=None) -> tuple[Trajectory | Table, int | None, str]:
    """``(estimate or reference, t0_ns or None, what it is)`` of one source (see the module)."""
    path, topic = _split_topic(str(spec))
    if topic is not None:
        from vanav.io.bagread import read_poses  # rosbags loads only for bags

        return read_poses(path, topic, frames, suite), 0, f"{path}:{topic}"
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    if is_bag(path):
        raise InputError(f"{path}: a bag: name the topic, {path}:/TOPIC (an Odometry, pose or NavSatFix topic)")
    if path.is_dir():
        if (path / "trajectory.csv").exists():
            path = path / "trajectory.csv"
        elif (path / "truth.csv").exists():
            path = path / "truth.csv"
        else:
            raise InputError(f"{path}: a folder with neither trajectory.csv nor truth.csv")
    if path.suffix.lower() in (".tum", ".txt"):
        return _tum(path, "enu" if frames == "enu" else "ned"), 0, f"{path} (TUM)"
    with open(path, encoding="utf-8-sig", errors="replace") as fh:
        header = [h.strip() for h in fh.readline().split(",")]
    if all(c in header for c in TRAJECTORY_COLUMNS):
        tr = load_trajectory(path)
        t0 = _trajectory_t0(path.parent, tr)
        clock = ", on the clock of the trajectory.tum beside it" if t0 is not None else ""
        return tr, t0, f"{path} ({'with' if tr.cov_pa is not None else 'without'} covariance{clock})"
    tab, faults = read_stream(path, STREAMS["truth"])
    for fl in faults:
        warnings.warn(fl.message(), DataWarning, stacklevel=2)
    t0 = None
    if (path.parent / "suite.toml").exists():
        from vanav.suite import load_suite

        t0 = load_suite(path.parent / "suite.toml").dataset.t0_ns or None
    return tab, t0, str(path)


def as_trajectory(obj, name: str = "") -> Trajectory:
    """An estimate from any source: a trajectory as it is, a reference table as a trajectory
    (NaN velocity where it has none; zero biases; its pose covariance where it carries the
    ``cov_*`` columns or reported 1-sigma ``sn..syaw``, else NaN 1-sigma)."""
    if isinstance(obj, Trajectory):
        return obj
    if not all(c in obj.columns for c in ("qw", "qx", "qy", "qz")):
        raise InputError(f"{name}: has no attitude; an estimate needs poses (the reference may be positions only)")
    n = len(obj)
    v = obj[["vn", "ve", "vd"]] if "vn" in obj.columns else np.full((n, 3), np.nan)
    x = np.column_stack([obj[["n", "e", "d"]], v, np.zeros((n, 3)), obj[["qw", "qx", "qy", "qz"]], np.zeros((n, 3))])
    sigma = np.full((n, 9), np.nan)
    cov = None
    from vanav.streams import TRAJECTORY_COV_COLUMNS

    if all(c in obj.columns for c in TRAJECTORY_COV_COLUMNS):
        cov = obj[list(TRAJECTORY_COV_COLUMNS)]
        iu = np.triu_indices(6)
        d = [k for k, (i, j) in enumerate(zip(*iu)) if i == j]
        sigma[:, [0, 1, 2, 6, 7, 8]] = np.sqrt(np.maximum(cov[:, d], 0.0))
    else:  # a reference table's reported 1-sigma (rtk.csv): the estimate's, attitude to body axes
        from vanav.evaluate import reference_covariance

        C = reference_covariance(obj)
        if C is not None:
            cov = C
            sigma[:, [0, 1, 2, 6, 7, 8]] = np.sqrt(np.maximum(np.diagonal(C, axis1=1, axis2=2), 0.0))
    return Trajectory(obj.t.copy(), x, sigma, np.full(n, "", dtype=object).astype(str), name, cov_pa=cov)


def as_reference(obj) -> Table:
    """A reference from any source: a table as it is, a trajectory as its table."""
    return obj.as_table() if isinstance(obj, Trajectory) else obj


def shifted(tab: Table, dt: float) -> Table:
    """``tab`` with its times moved by ``dt`` seconds."""
    data = tab.data.copy()
    data[:, 0] += dt
    return Table(tab.columns, data)


def on_clock(tab: Table, t0_from: int | None, t0_to: int | None) -> Table:
    """A table whose ``t = 0`` is at ``t0_from`` put on the clock whose ``t = 0`` is ``t0_to``
    (unchanged when either is unknown: both are then taken to share one clock)."""
    if t0_from is None or t0_to is None or t0_from == t0_to:
        return tab
    return shifted(tab, (t0_from - t0_to) * 1e-9)
