"""The :class:`Dataset`: every stream of one mission plus its sensor suite.

Both backends read a Dataset. :func:`load` assembles one from what a reader returns (a dataset
directory of CSV streams, or a ROS bag), with the suite chosen by :func:`resolve_suite` -- the
one place that decides which suite applies when none is given; :meth:`Dataset.save` writes the
directory back exactly.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vanav.errors import DataWarning, InputError
from vanav.geometry import euler_to_rot, rot_to_euler
from vanav.io import is_bag, read_stream, write_stream
from vanav.io.atomic import default_mode
from vanav.io.csvstream import StampClock
from vanav.io.outputs import claim_dataset_dir, record_outputs
from vanav.streams import STREAM_NAMES, STREAMS, Fault, Table
from vanav.suite import Suite, default_suite, load_suite, save_suite

__all__ = ["Dataset", "load", "check_imu_axes", "check_tag_convention", "check_tag_columns", "resolve_suite", "suite_candidates", "STREAM_NAMES"]


@dataclass(frozen=True)
class Gap:
    """An IMU gap: no sample between ``t_start`` and ``t_start + duration``."""

    t_start: float
    duration: float


@dataclass
class Dataset:
    """Time-ordered arrays per stream plus the suite. Optional streams are ``None`` when absent.

    Times are float seconds since ``suite.dataset.t0_ns`` (the original clock, int64 ns).
    ``faults`` lists the rows dropped while loading; ``imu_gaps`` the IMU gaps found.
    """

    suite: Suite
    imu: Table
    dvl: Table | None = None
    tag_pose: Table | None = None
    tag_detections: Table | None = None
    gnss: Table | None = None
    position: Table | None = None
    truth: Table | None = None
    rtk: Table | None = None
    faults: list[Fault] = field(default_factory=list)
    imu_gaps: list[Gap] = field(default_factory=list)
    source: str = ""
    recording: object = None  # a bag's BagInfo: its topics and what vanav read them as

    # -- access ----------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.suite.dataset.name or (Path(self.source).name if self.source else "dataset")

    @property
    def t0_ns(self) -> int:
        return self.suite.dataset.t0_ns

    @property
    def t_start(self) -> float:
        return float(self.imu.t[0])

    @property
    def t_end(self) -> float:
        return float(self.imu.t[-1])

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start

    def streams(self) -> dict[str, Table]:
        """The streams that are present, by name."""
        return {n: getattr(self, n) for n in STREAM_NAMES if getattr(self, n) is not None}

    def between(self, t_start: float = -math.inf, t_end: float = math.inf) -> "Dataset":
        """A copy restricted to ``t_start <= t < t_end`` (streams left empty become ``None``)."""
        changes = {}
        init = self.suite.initial_state
        if init is not None and init.has_state and (init.t_s or 0.0) < t_start:
            # the initial state no longer applies to the cut; keep its sigmas (P0) only
            sig = dataclasses.replace(init, t_s=None, p_n_m=None, v_n_m_s=None, rpy_deg=None, b_acc=None, b_gyro=None)
            changes["suite"] = self.suite.replace(initial_state=sig)
        for n, tab in self.streams().items():
            sub = tab.between(t_start, t_end)
            if n == "imu" and len(sub) == 0:
                raise InputError(f"{self.name}: no IMU samples between {t_start} s and {t_end} s")
            changes[n] = sub if len(sub) else None
        return dataclasses.replace(self, **changes)

    def without(self, *names: str) -> "Dataset":
        """A copy without the named optional streams (e.g. ``without("tag_pose")``)."""
        for n in names:
            if n not in STREAM_NAMES or n == "imu":
                raise ValueError(f"not an optional stream: {n!r}")
        return dataclasses.replace(self, **{n: None for n in names})

    def equals(self, other: "Dataset") -> bool:
        """Exact equality of every stream and of the suite."""
        a, b = self.streams(), other.streams()
        return a.keys() == b.keys() and all(a[k].equals(b[k]) for k in a) and self.suite.to_dict() == other.suite.to_dict()

    def summary(self) -> str:
        """A few lines that say what the dataset holds."""
        out = [f"dataset {self.name}: {self.duration:.1f} s of IMU at {self.imu_rate_hz():.0f} Hz ({len(self.imu)} samples)"]
        for n, tab in self.streams().items():
            if n == "imu":
                continue
            extra = ""
            if n == "dvl":
                extra = f", {int(np.sum(tab['valid'] == 0))} without bottom lock"
            if n == "tag_pose":
                extra = f", {int(np.sum(tab['n_tags'] < self.suite.tags.min_tags if self.suite.tags else 0))} with too few tags"
            rate = (len(tab) - 1) / (tab.t[-1] - tab.t[0]) if len(tab) > 1 and tab.t[-1] > tab.t[0] else float("nan")
            out.append(f"  {n:9s} {len(tab):6d} rows, {tab.t[0]:7.2f}..{tab.t[-1]:7.2f} s, ~{rate:.1f} Hz{extra}")
        for f in self.faults:
            out.append(f"  dropped: {f.message()}")
        if self.imu_gaps:
            g = max(self.imu_gaps, key=lambda g: g.duration)
            out.append(f"  imu gaps: {len(self.imu_gaps)} (largest {g.duration:.3f} s at t = {g.t_start:.3f} s)")
        return "\n".join(out)

    def imu_rate_hz(self) -> float:
        dt = np.diff(self.imu.t)
        return float(1.0 / np.median(dt)) if dt.size else float("nan")

    # -- files -----------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write the dataset directory. A new directory appears complete or not at all.

        An existing ``path`` is refused unless ``overwrite`` and it is a vanav dataset directory
        (nothing in it but what vanav writes there, :data:`vanav.io.outputs.DATASET_ENTRIES`);
        then its streams are replaced one file at a time and streams this dataset lacks removed."""
        path = claim_dataset_dir(path, overwrite, hint="overwrite=True")
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
            try:
                self._write_files(tmp)
                os.chmod(tmp, default_mode(directory=True))  # mkdtemp makes 0700 folders
                os.replace(tmp, path)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        else:
            self._write_files(path)
            for n in STREAM_NAMES:  # streams this dataset lacks must not linger from an old one
                if getattr(self, n) is None and (path / STREAMS[n].filename).exists():
                    (path / STREAMS[n].filename).unlink()
        record_outputs(path.parent, [path.name])
        return path

    def _write_files(self, folder: Path) -> None:
        for n, tab in self.streams().items():
            write_stream(folder / STREAMS[n].filename, tab, STREAMS[n])
        save_suite(self.suite, folder / "suite.toml")


def _find_gaps(t: np.ndarray, rate_hz: float, factor: float) -> list[Gap]:
    dt = np.diff(t)
    nominal = 1.0 / rate_hz if rate_hz > 0 else float(np.median(dt))
    idx = np.flatnonzero(dt > factor * nominal)
    return [Gap(float(t[i]), float(dt[i])) for i in idx]


def suite_candidates(path: str | os.PathLike) -> list[Path]:
    """Where the suite of an input is looked for when none is given, in order: a dataset
    directory's ``suite.toml``; ``INPUT.suite.toml`` beside a bag or an image folder (what
    ``vanav simulate`` writes); for an image folder, the ``suite.toml`` of the folder holding it."""
    path = Path(path)
    out = []
    if path.is_dir() and not is_bag(path):
        out.append(path / "suite.toml")
    out.append(Path(str(path) + ".suite.toml"))
    if path.is_dir() and not is_bag(path) and not (path / STREAMS["imu"].filename).exists():
        out.append(path.parent / "suite.toml")
    return out


def resolve_suite(path: str | os.PathLike, suite: Suite | str | os.PathLike | None = None,
                  what: str = "sensor suite") -> Suite:
    """The suite for the input at ``path``: ``suite`` itself (a :class:`Suite` or a file), else the
    first of :func:`suite_candidates` that exists, else the paper's suite with a :class:`DataWarning`
    that says so (``what`` names the part of the suite the caller relies on)."""
    if isinstance(suite, Suite):
        return suite
    if suite is not None:
        return load_suite(suite)
    path = Path(path)
    found = next((c for c in suite_candidates(path) if os.path.lexists(c)), None)
    if found is not None:
        return load_suite(found)
    looked = ", ".join(c.name for c in suite_candidates(path))
    warnings.warn(f"{path}: no suite.toml (looked for {looked}); assuming the paper's {what} "
                  "(vanav.suite.default_suite)", DataWarning, stacklevel=3)
    return dataclasses.replace(default_suite(), keys_given=frozenset(), source="")


def load(path: str | os.PathLike, suite: Suite | str | os.PathLike | None = None) -> Dataset:
    """Load a dataset directory (``imu.csv`` required; the other streams optional) or a ROS bag
    (ROS1 ``.bag``, ROS2 sqlite3 or MCAP; see :mod:`vanav.io.bag`).

    ``suite`` (a :class:`Suite` or a file) overrides the input's own; without it the suite is
    found by :func:`resolve_suite` (``suite.toml`` in the directory, ``INPUT.suite.toml`` beside a
    bag), else the paper's suite is used and a warning says so.
    Bad input raises :class:`InputError`; dropped rows and IMU gaps are warned about
    (:class:`DataWarning`) and recorded in ``faults`` / ``imu_gaps``.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    if path.is_dir() and path.name.endswith(".mcap.part") and any(path.glob("*.mcap")):
        inner = next(path.glob("*.mcap"))
        raise InputError(f"{path}: an interrupted vanav live recording; read what it holds with: vanav run {inner} "
                         "--suite SUITE.toml (the suite of the live run)")
    bag = is_bag(path)
    if not bag and not path.is_dir():
        raise InputError(f"{path}: not a dataset directory (expected a folder with imu.csv)")
    the_suite = resolve_suite(path, suite)
    recording = None
    if bag:
        from vanav.io.bag import read_bag  # rosbags loads only for bags

        streams, faults, t0_ns, recording = read_bag(path, the_suite)
        info = the_suite.dataset
        if not info.t0_ns:
            the_suite = the_suite.replace(dataset=dataclasses.replace(info, t0_ns=t0_ns, name=info.name or path.stem))
        the_suite = _imu_noise_from_messages(the_suite, recording, streams["imu"], path)
        gaps: list[Gap] = []
    else:
        streams, faults, clock = _read_directory(path, the_suite)
        dt = np.diff(streams["imu"].t)
        rate = 1.0 / float(np.median(dt)) if dt.size > 2 else float("nan")
        if np.isfinite(rate) and not 1.0 / 30.0 < rate / the_suite.imu.rate_hz < 30.0:
            unit = "nanoseconds" if clock.nanoseconds else "seconds"
            raise InputError(f"{path / 'imu.csv'}: its stamps, read as {unit}, put the IMU at {rate:.4g} Hz, but [imu] "
                             f"rate_hz is {the_suite.imu.rate_hz:g} (stamps in another unit? t is seconds, t_ns nanoseconds)")
        for note in clock.notes:
            warnings.warn(note, DataWarning, stacklevel=2)
        if clock.nanoseconds and not the_suite.dataset.t0_ns:
            info = the_suite.dataset
            the_suite = the_suite.replace(dataset=dataclasses.replace(info, t0_ns=clock.t0_ns))
        imu_cfg = the_suite.imu
        gaps = _find_gaps(streams["imu"].t, imu_cfg.rate_hz, imu_cfg.gap_factor)
        if gaps:
            g = max(gaps, key=lambda g: g.duration)
            warnings.warn(
                f"{path / 'imu.csv'}: {len(gaps)} gap(s) longer than {imu_cfg.gap_factor / imu_cfg.rate_hz:.3f} s "
                f"(largest {g.duration:.3f} s at t = {g.t_start:.3f} s)",
                DataWarning,
                stacklevel=2,
            )
    for fl in faults:
        warnings.warn(fl.message(), DataWarning, stacklevel=2)
    ds = Dataset(suite=the_suite, faults=faults, imu_gaps=gaps, source=str(path), recording=recording, **streams)
    check_imu_axes(ds)  # before any work: a wrong IMU frame runs to kilometres of error
    check_tag_convention(ds)
    check_tag_columns(ds)
    return ds


def check_tag_columns(ds: Dataset) -> None:
    """Stop with one line when the suite has several bundles (cameras) and the bundle poses do
    not say which each is of: read as all of the first, they would put the vehicle at the wrong
    dock (through the wrong camera)."""
    tp, tags = ds.tag_pose, ds.suite.tags
    src = ds.source or ds.name
    td = ds.tag_detections
    if td is not None and len(ds.suite.cameras) > 1 and "camera" not in td:
        names = ", ".join(c.name for c in ds.suite.cameras)
        raise InputError(f"{src}: tag_detections: no 'camera' column, but the suite has {len(ds.suite.cameras)} cameras "
                         f"({names}): each tag's corners must say which camera saw them (0-based, in [[camera]] order)")
    if tp is None or tags is None:
        return
    if len(tags.bundles) > 1 and "bundle" not in tp:
        names = ", ".join(b.name for b in tags.bundles)
        raise InputError(f"{src}: tag_pose: no 'bundle' column, but the suite has {len(tags.bundles)} bundles ({names}): "
                         "each pose must say which it is of (0-based, in [[tags.bundle]] order)")
    if len(ds.suite.cameras) > 1 and "camera" not in tp:
        names = ", ".join(c.name for c in ds.suite.cameras)
        raise InputError(f"{src}: tag_pose: no 'camera' column, but the suite has {len(ds.suite.cameras)} cameras ({names}): "
                         "each pose must say which took it (0-based, in [[camera]] order)")


def check_tag_convention(ds: Dataset) -> None:
    """Stop with one line when the bundle poses put the camera behind the tag wall (``z > 0`` in
    the bundle frame, whose z points into the wall) in most rows: they are then ``T_tag^cam``,
    the bundle in the camera frame (as apriltag_ros publishes), read as ``T_cam^tag``."""
    tp = ds.tag_pose
    if tp is None or len(tp) < 5:
        return
    behind = float(np.mean(tp["z"] > 0))
    if behind > 0.8:
        hint = ("set [topics] tag_pose_convention = \"bundle_in_camera\" if the topic holds the bundle in the camera frame"
                if ds.recording is not None else "tag_pose.csv holds T_cam^tag, the camera in the bundle frame")
        raise InputError(f"{ds.source or ds.name}: tag_pose: the camera is behind the tag wall (z > 0 in the bundle "
                         f"frame) in {100 * behind:.0f}% of the bundle poses: {hint}")


#: a window of IMU data is still or slow when its mean angular rate and the spread of its
#: specific-force norm are below these
STILL_RATE_RAD_S, STILL_FORCE_SPREAD = 0.1, 0.5


def _axis_rotations() -> list[np.ndarray]:
    """The 24 rotations that map axes onto axes, the identity and roll 180 deg (FLU -> FRD) first."""
    out = []
    for rpy in [(0, 0, 0), (180, 0, 0)] + [(r, p, y) for r in (0, 90, 180, 270) for p in (0, 90, 180, 270)
                                           for y in (0, 90, 180, 270)]:
        R = euler_to_rot(*np.radians(rpy))
        R = np.round(R)
        if not any(np.array_equal(R, o) for o in out):
            out.append(R)
    return out


def check_imu_axes(ds: Dataset) -> None:
    """Stop with one line when the IMU's specific force, rotated into the body frame by ``[imu]
    rotation_rpy_deg``, does not point up against gravity (``f_z ~ -g`` in FRD) over the first
    still or slow second: a REP-103 IMU (FLU, ``+9.81`` on z at rest), gravity removed by the
    driver, or units of g. The line suggests the rotation or unit that fits."""
    imu = ds.imu
    t = imu.t
    if t.size < 10:
        return
    rate = 1.0 / float(np.median(np.diff(t)))
    n = max(1, int(round(rate)))  # one second of samples
    m = min(t.size // n, 60)
    if m == 0:
        return
    R = ds.suite.imu.R_imu_to_body
    f = (imu[["ax", "ay", "az"]][: m * n] @ R.T).reshape(m, n, 3)
    w = (imu[["wx", "wy", "wz"]][: m * n] @ R.T).reshape(m, n, 3)
    spread = np.std(np.linalg.norm(f, axis=2), axis=1)
    still = (np.mean(np.linalg.norm(w, axis=2), axis=1) < STILL_RATE_RAD_S) & (spread < STILL_FORCE_SPREAD)
    k = int(np.argmax(still)) if np.any(still) else int(np.argmin(spread))
    fb = np.mean(f[k], axis=0)
    g = float(np.linalg.norm(fb))
    where = f"{ds.source or ds.name}: imu (t = {t[k * n]:.1f}..{t[min((k + 1) * n, t.size) - 1]:.1f} s)"
    if g < 2.0:
        unit = " (units of g? vanav reads m/s^2)" if 0.6 < g < 1.4 else " (the driver removed gravity? vanav needs the specific force, gravity included)"
        raise InputError(f"{where}: the specific force averages {g:.2f} m/s^2 while still or slow, not about 9.8{unit}")
    if g > 30.0:
        raise InputError(f"{where}: the specific force averages {g:.4g} m/s^2 while still or slow, not about 9.8 "
                         "(units of mg or raw counts? vanav reads m/s^2)")
    if fb[2] < -0.7 * g:
        return
    best = min(_axis_rotations(), key=lambda A: float(np.linalg.norm(A @ fb - np.array([0.0, 0.0, -g]))))
    rpy = np.degrees(rot_to_euler(best @ R))
    fix = "[" + ", ".join(f"{v:g}" for v in np.round(rpy, 6) + 0.0) + "]"
    flu = ""
    if np.allclose(best, np.diag([1.0, -1.0, -1.0])):
        keep = " and keeps the yaw you gave" if np.any(np.asarray(ds.suite.imu.rotation_rpy_deg) != 0) else ""
        flu = (f" (a roll of 180 deg: REP-103 FLU axes, or an IMU upside down{keep}; gravity shows roll and pitch only, "
               "an FLU IMU aligned with the body is [180, 0, 0])")
    frame = f", frame_id {ds.recording.imu_frame_id!r}" if getattr(ds.recording, "imu_frame_id", "") else ""
    raise InputError(f"{where}{frame}: specific force [{fb[0]:.2f}, {fb[1]:.2f}, {fb[2]:.2f}] m/s^2 in the body frame "
                     f"while still or slow; vanav's body frame is FRD (z down, f_z about -9.8 at rest): "
                     f"set [imu] rotation_rpy_deg = {fix}{flu}")


def _imu_noise_from_messages(suite: Suite, recording, imu: Table, path: Path) -> Suite:
    """Noise densities from the IMU messages' covariances where the suite gives none:
    ``density = sigma / sqrt(rate)`` (a per-sample variance ``sigma^2`` at ``rate`` Hz)."""
    given = suite.keys_given
    if recording is None or recording.imu_variances is None or given is None \
            or {"imu.accel_noise_density", "imu.gyro_noise_density"} & given:
        return suite
    dt = np.diff(imu.t)
    rate = float(1.0 / np.median(dt)) if dt.size else suite.imu.rate_hz
    va, vg = recording.imu_variances
    acc, gyr = math.sqrt(va / rate), math.sqrt(vg / rate)
    warnings.warn(f"{path}: [imu] gives no noise densities; took accel_noise_density = {acc:.3g} and "
                  f"gyro_noise_density = {gyr:.3g} from the IMU messages' covariances at {rate:.0f} Hz",
                  DataWarning, stacklevel=3)
    said = dict(suite.value_sources, **{f"imu.{k}_noise_density": "the IMU messages' covariances" for k in ("accel", "gyro")})
    return suite.replace(imu=dataclasses.replace(suite.imu, accel_noise_density=acc, gyro_noise_density=gyr),
                         value_sources=said)


def _read_directory(path: Path, suite: Suite) -> tuple[dict[str, Table], list[Fault], StampClock]:
    """The CSV streams of a dataset directory that are present (``imu.csv`` required), on one
    clock (seconds, or nanosecond stamps made seconds since ``t0_ns``)."""
    limits = suite.imu.sensor_range()
    streams: dict[str, Table] = {}
    faults: list[Fault] = []
    clock = StampClock(t0_ns=suite.dataset.t0_ns)
    for n, spec in STREAMS.items():
        f = path / spec.filename
        if n != "imu" and not os.path.lexists(f):  # a broken link is there, and an error, not an absent stream
            continue
        tab, fl = read_stream(f, spec, imu_limits=limits if n == "imu" else None, clock=clock)
        streams[n] = tab
        faults.extend(fl)
    return streams, faults, clock
