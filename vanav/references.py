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
from pathlib import Path

import numpy as np

from vanav.errors import InputError
from vanav.io import is_bag, read_stream
from vanav.streams import STREAMS, TRAJECTORY_COLUMNS, Table
from vanav.trajectory import Trajectory, load_trajectory

__all__ = ["load_source", "as_trajectory", "on_one_clock"]

_REF_COLUMNS = ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz")


def _split_topic(spec: str) -> tuple[Path, str | None]:
    """``PATH:TOPIC`` -> (PATH, TOPIC) when PATH is a bag; else (spec, None)."""
    if ":/" in spec:
        head, _, topic = spec.rpartition(":/")
        if os.path.exists(head) and is_bag(head):
            return Path(head), "/" + topic
    return Path(spec), None


def _tum(path: Path, frames: str) -> Table:
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except (ValueError, OSError) as exc:
        raise InputError(f"{path}: not a TUM file of 't x y z qx qy qz qw' rows ({exc})") from None
    if data.shape[1] != 8 or data.shape[0] == 0:
        raise InputError(f"{path}: not a TUM file ({data.shape[1]} columns; TUM has t x y z qx qy qz qw)")
    t, p, q = data[:, 0], data[:, 1:4], np.column_stack([data[:, 7], data[:, 4:7]])
    if np.any(np.diff(t) <= 0):
        raise InputError(f"{path}: line {int(np.flatnonzero(np.diff(t) <= 0)[0]) + 2}: timestamps must increase")
    if frames == "enu":
        from vanav.io.bagread import ros_to_ned

        p, q, _ = ros_to_ned(p, q, "enu", "flu")
    v = np.column_stack([np.gradient(p[:, i], t) for i in range(3)]) if t.size > 1 else np.zeros((t.size, 3))
    return Table(_REF_COLUMNS, np.column_stack([t, p, v, q]))


def _trajectory_t0(folder: Path, tr: Trajectory) -> int | None:
    """The epoch time of a trajectory.csv's ``t = 0``, from the trajectory.tum vanav wrote beside it."""
    tum = folder / "trajectory.tum"
    if not tum.is_file():
        return None
    with open(tum, encoding="utf-8") as fh:
        first = fh.readline().split()
    if not first:
        return None
    ok = np.flatnonzero(np.asarray(tr.mode) != "invalid")
    t_first = float(tr.t[ok[0]]) if ok.size else float(tr.t[0])
    return int(round((float(first[0]) - t_first) * 1e9))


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
        return tr, _trajectory_t0(path.parent, tr), f"{path} ({'with' if tr.cov_pa is not None else 'without'} covariance)"
    tab, faults = read_stream(path, STREAMS["truth"])
    for fl in faults:
        import warnings

        from vanav.errors import DataWarning

        warnings.warn(fl.message(), DataWarning, stacklevel=2)
    t0 = None
    if (path.parent / "suite.toml").exists():
        from vanav.suite import load_suite

        t0 = load_suite(path.parent / "suite.toml").dataset.t0_ns or None
    return tab, t0, str(path)


def as_trajectory(obj, name: str = "") -> Trajectory:
    """An estimate from any source: a trajectory as it is, a reference table as a trajectory
    without covariance (NaN 1-sigma; zero biases)."""
    if isinstance(obj, Trajectory):
        return obj
    if not all(c in obj.columns for c in ("qw", "qx", "qy", "qz")):
        raise InputError(f"{name}: has no attitude; an estimate needs poses (the reference may be positions only)")
    n = len(obj)
    x = np.column_stack([obj[["n", "e", "d"]], obj[["vn", "ve", "vd"]], np.zeros((n, 3)), obj[["qw", "qx", "qy", "qz"]],
                         np.zeros((n, 3))])
    return Trajectory(obj.t.copy(), x, np.full((n, 9), np.nan), np.full(n, "", dtype=object).astype(str), name)


def on_one_clock(est: Trajectory, t0_est: int | None, ref: Table, t0_ref: int | None) -> tuple[Trajectory, Table]:
    """The estimate and the reference on the estimate's clock (the reference shifted by the
    difference of their ``t0_ns`` when both are known)."""
    if t0_est is None or t0_ref is None:
        return est, ref
    shift = (t0_ref - t0_est) * 1e-9
    if shift == 0.0:
        return est, ref
    data = ref.data.copy()
    data[:, 0] = data[:, 0] + shift
    return est, Table(ref.columns, data)
