"""What every backend reads from a dataset: the initial state and the usable measurements.

One place for the choices that must be the same in the MEKF and the factor graphs, so that
their results can be compared on equal terms: where the state starts, which streams are used,
the acceptance rules (DVL bottom lock and speed, Algorithm 1 for tag poses) with their rejection
counts, and the aid built from each accepted measurement by the shared sensor models.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Sequence

import numpy as np

from vanav.dataset import Dataset, check_imu_axes, check_tag_columns
from vanav.errors import DataWarning, InputError
from vanav.geometry import euler_to_quat, quat_to_rot, rot_to_euler
from vanav.models import CORNER_REJECT_REASONS, DvlModel, GnssModel, PositionAid, TagBundleModel, TagCornerModel, TagSite
from vanav.models.tags import bundle_column, camera_column
from vanav.runstats import StreamCounts
from vanav.streams import BEAM_COLUMNS, DVL_COV_COLUMNS, STREAMS, TAG_CORNER_COLUMNS, validate_rows
from vanav.suite import DvlConfig, TagsConfig

__all__ = ["initial_state", "state_from_tag_pose", "prepare", "check_imu_axes", "complete_suite", "collect_measurements", "collect_tag_corners", "collect_tag_poses", "TagCorners", "TagPoses6", "unit_quaternions", "Events", "mode_labels",
           "AID_STREAMS", "MODES", "SENSORS"]

#: the measurement streams a backend may use (``aids`` in ``[mekf]`` / ``[graph]``), each with
#: its acceptance counts in the run statistics
AID_STREAMS = ("dvl", "tags", "gnss", "position")

#: the ``mode`` labels of a trajectory row: what aided the estimate within the last second (in
#: this precedence), plain INS without any aid, the MEKF's DVL dead reckoning in a dropout; the
#: first second after an IMU gap the estimate restarted over (``restart``), and a row whose
#: estimate is not a number (``invalid``, never silently written as a valid row)
MODES = ("tag", "gnss", "position", "dvl", "ins", "dead-reckoning", "restart", "invalid")
_AIDED = MODES[:4]

#: the sensor names of the aids (chi-square gates, Huber thresholds and NIS are kept per sensor)
#: (``tag_corners``, ``tag_pose``: the factor graphs' tag factors of ``[graph] tag_factor``)
SENSORS = ("dvl", "dvl_beam", "tag_position", "tag_heading", "gravity", "gnss", "position", "tag_corners", "tag_pose")
ABSOLUTE_SENSORS = ("tag_position", "gnss", "position", "tag_corners", "tag_pose")  # the aids that fix the position


def unit_quaternions(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def prepare(ds: Dataset) -> Dataset:
    """The dataset as every backend reads it: each stream through the stream model's row checks
    (a Dataset made in Python gets the same as a loaded one: non-finite and impossible rows are
    dropped, warned about and added to ``faults``; times that do not increase stop with one line),
    and the suite completed by :func:`complete_suite`."""
    streams, new = {}, []
    for name, tab in ds.streams().items():
        limits = ds.suite.imu.sensor_range() if name == "imu" else None
        checked, fl = validate_rows(STREAMS[name], tab.columns, tab.data, np.arange(len(tab)), f"{ds.name}: {name}",
                                    imu_limits=limits, row_word="row")
        if fl:
            streams[name] = checked
            new.extend(fl)
    for fl in new:
        warnings.warn(fl.message(), DataWarning, stacklevel=3)
    if new:
        ds = dataclasses.replace(ds, faults=[*ds.faults, *new], **streams)
    check_imu_axes(ds)
    check_tag_columns(ds)
    return complete_suite(ds)


def imu_segments(ds: Dataset) -> list[tuple[float, float]]:
    """``(t_start, t_end)`` of the stretches of IMU data between gaps longer than ``[imu]
    max_gap_s`` (``t_end`` exclusive: the first sample after the gap, or infinity): no estimator
    bridges such a gap; :func:`vanav.run` restarts after it."""
    t = ds.imu.t
    cut = np.flatnonzero(np.diff(t) > ds.suite.imu.max_gap_s) + 1
    starts = np.concatenate([[0], cut])
    ends = [float(t[i]) for i in cut] + [math.inf]
    return [(float(t[s]), e) for s, e in zip(starts, ends)]


def complete_suite(ds: Dataset) -> Dataset:
    """A stream without its suite section would be ignored silently: use the section's defaults
    instead and say so."""
    changes = {}
    if "imu" not in ds.suite.sections_given:
        warnings.warn(f"{ds.name}: no [imu] section; using the paper's ADIS16490 noise densities and bias time "
                      "constants (give [imu] for your IMU: the covariance depends on them)", DataWarning, stacklevel=3)
    site_given = ds.suite.keys_given is None or "site.latitude_deg" in ds.suite.keys_given
    if not site_given:
        warnings.warn(f"{ds.name}: no [site] latitude_deg; gravity is computed for the paper's latitude "
                      f"{ds.suite.site.latitude_deg:.4f} deg (Trondheim): give [site] latitude_deg for yours "
                      "(about 1 cm/s^2 of gravity per 10 deg, a vertical drift)", DataWarning, stacklevel=3)
    if ds.dvl is not None and ds.suite.dvl is None:
        changes["dvl"] = DvlConfig()
        warnings.warn(f"{ds.name}: dvl data but no [dvl] section; using its defaults (lever arm 0, "
                      f"sigma {DvlConfig().sigma_m_s} m/s)", DataWarning, stacklevel=3)
    if (ds.tag_pose is not None or ds.tag_detections is not None) and ds.suite.tags is None:
        changes["tags"] = TagsConfig()
        warnings.warn(f"{ds.name}: tag poses or corners but no [tags] section; using its defaults (psi_off "
                      f"{TagsConfig().psi_off_deg} deg, d_thres {TagsConfig().d_thres_m} m)", DataWarning, stacklevel=3)
    return dataclasses.replace(ds, suite=ds.suite.replace(**changes)) if changes else ds


def tag_model(ds: Dataset) -> TagSite | None:
    """Every tag region of the dataset's suite (``None`` without ``[tags]``)."""
    return TagSite.from_suite(ds.suite) if ds.suite.tags else None


def state_from_tag_pose(tags: TagBundleModel, t_cam_tag, q_cam_tag, f_b) -> np.ndarray:
    """The INS state at an accepted bundle pose: position and heading from the pose, roll and pitch
    from the specific force ``f_b`` of that instant (gravity's direction), zero velocity and biases."""
    p, R = tags.body_pose(quat_to_rot(unit_quaternions(np.asarray(q_cam_tag, dtype=float))), t_cam_tag)
    g = -np.asarray(f_b) / np.linalg.norm(f_b)  # gravity's direction in the body frame
    roll, pitch = math.atan2(g[1], g[2]), -math.asin(np.clip(g[0], -1, 1))
    q = euler_to_quat(roll, pitch, rot_to_euler(R)[2])
    return np.concatenate([p, np.zeros(6), q, np.zeros(3)])


def initial_state(ds: Dataset, tags: TagSite | None, f_b: np.ndarray) -> tuple[int, np.ndarray, str]:
    """``(k0, x0, source)``: the IMU index to start at and the state there.

    From ``[initial_state]``; else the first truth sample (the RTK INS, as the paper does);
    else the first accepted tag pose (roll and pitch from the accelerometer, zero velocity).
    """
    t = ds.imu.t
    init = ds.suite.initial_state
    if init is not None and init.has_state:
        t_s = t[0] if init.t_s is None else init.t_s
        if t_s < t[0] - 0.05:
            raise InputError(f"suite [initial_state] t_s = {t_s}: before the first IMU sample ({t[0]:.3f} s)")
        k0 = int(np.searchsorted(t, t_s - 1e-9))
        if k0 >= t.size:
            raise InputError(f"suite [initial_state] t_s = {t_s}: after the last IMU sample ({t[-1]:.3f} s)")
        return k0, init.vector(), "initial_state"
    if ds.truth is not None:
        tr = ds.truth
        k0 = int(np.searchsorted(t, tr.t[0] - 1e-9))
        if k0 >= t.size:
            raise InputError("truth.csv: starts after the last IMU sample")
        tk = t[k0]
        i = int(np.clip(np.searchsorted(tr.t, tk), 0, len(tr) - 1))
        pv = np.array([np.interp(tk, tr.t, tr[c]) for c in ("n", "e", "d", "vn", "ve", "vd")])
        q = unit_quaternions(tr[["qw", "qx", "qy", "qz"]][i])
        return k0, np.concatenate([pv, np.zeros(3), q, np.zeros(3)]), "truth"
    if ds.tag_pose is not None and tags is not None:
        tp = ds.tag_pose
        for row, b, c in zip(tp.data, bundle_column(tp), camera_column(tp)):
            if tags.reject_reason(row[1:4], int(row[8]), b, c) is None:
                k0 = int(np.searchsorted(t, row[0] - 1e-9))
                if k0 >= t.size:
                    break
                return k0, state_from_tag_pose(tags.bundle(b, c), row[1:4], row[4:8], f_b[k0]), "tag"
    raise InputError(f"{ds.name}: no initial state (give [initial_state] in suite.toml, truth.csv or accepted tag poses)")


_IU3, _IU6 = np.triu_indices(3), np.triu_indices(6)


def collect_measurements(ds: Dataset, aids=("dvl", "tags"), use_front_end_cov: bool = True,
                         heading_gradient: str = "exact", t_min: float = -math.inf, t_max: float = math.inf):
    """``(items, counts, tags)``: ``(t, aid)`` for every accepted measurement with ``t_min <= t <= t_max``
    in time order, the :class:`~vanav.runstats.StreamCounts` per stream (totals and rejections by
    reason) and the tag model.

    Acceptance is the shared models' (:meth:`DvlModel.reject_reason`, Algorithm 1 in
    :meth:`TagBundleModel.reject_reason`); a tag pose gives a position and a heading aid, with the
    front end's covariance when ``use_front_end_cov`` and ``tag_pose.csv`` carries it.
    """
    suite = ds.suite
    items: list = []
    stats: dict[str, StreamCounts] = {}

    def inside(tm):
        return t_min - 1e-9 <= tm <= t_max + 1e-9

    if "dvl" in aids and ds.dvl is not None and suite.dvl is not None:
        dvl = DvlModel.from_config(suite.dvl)
        tab = ds.dvl
        alt = tab["altitude"] if "altitude" in tab else np.full(len(tab), np.nan)
        vel = tab[["vx", "vy", "vz"]]
        counts = StreamCounts(len(tab), {"no_bottom_lock": 0, "over_speed": 0, "altitude": 0})
        beams = None  # a ping some beams lost: its valid beams aid one by one ([dvl] partial_lock = "beams")
        if suite.dvl.partial_lock == "beams" and all(c in tab for c in BEAM_COLUMNS):
            beams = (tab[list(BEAM_COLUMNS[:4])], tab[list(BEAM_COLUMNS[4:])] > 0.5)
        cov = None
        if suite.dvl.covariance == "report" and "cov_vx_vx" in tab:  # the sample's own covariance
            iu = _IU3
            cov = np.zeros((len(tab), 3, 3))
            cov[:, iu[0], iu[1]] = tab[list(DVL_COV_COLUMNS)]
            cov = cov + np.swapaxes(np.triu(cov, 1), -1, -2)
        for i, tm in enumerate(tab.t):
            why = dvl.reject_reason(vel[i], bool(tab["valid"][i]), alt[i])
            if why == "no_bottom_lock" and beams is not None and beams[1][i].any():
                aids = dvl.beam_aids(beams[0][i], beams[1][i], alt[i], None if cov is None else cov[i])
                if aids:
                    counts.beam_pings += 1
                    counts.beams_used += len(aids)
                    if inside(tm):
                        items.extend((float(tm), a) for a in aids)
                    continue
                why = dvl.beam_reject_reason(beams[0][i], beams[1][i], alt[i]) or "no_bottom_lock"  # its own reason
            if why:
                counts.rejected[why] += 1
            elif inside(tm):
                items.append((float(tm), dvl.aid(vel[i], None if cov is None else cov[i])))
        stats["dvl"] = counts
    tags = tag_model(ds) if "tags" in aids and ds.tag_pose is not None else None
    if tags is not None:
        tp = ds.tag_pose
        has_cov = "cov_x_x" in tp
        iu = _IU6
        counts = StreamCounts(len(tp), {"too_few_tags": 0, "too_far": 0})
        key = np.column_stack([bundle_column(tp), camera_column(tp)])  # (bundle, camera) of each row
        use = []
        for i, row in enumerate(tp.data):
            why = tags.reject_reason(row[1:4], int(row[8]), key[i, 0], key[i, 1])
            if why:
                counts.rejected[why] = counts.rejected.get(why, 0) + 1
            elif inside(row[0]):
                use.append(i)
        use = np.asarray(use, dtype=np.int64)
        for b, c in np.unique(key[use], axis=0):  # the accepted ones, the chain at once per bundle and camera
            rows = tp.data[use[(key[use, 0] == b) & (key[use, 1] == c)]]
            cov = None
            if has_cov:
                cov = np.zeros((len(rows), 6, 6))
                cov[:, iu[0], iu[1]] = rows[:, 9:30]
                cov = cov + np.swapaxes(np.triu(cov, 1), -1, -2)
            R_ct = quat_to_rot(unit_quaternions(rows[:, 4:8]))
            pairs = tags.bundle(b, c).aids_many(R_ct, rows[:, 1:4], cov, use_front_end_cov=use_front_end_cov and has_cov,
                                      gradient=heading_gradient)
            for tm, pair in zip(rows[:, 0].tolist(), pairs):
                pair[0].camera = pair[1].camera = int(c)
                items.append((tm, pair[0]))
                items.append((tm, pair[1]))
        stats["tags"] = counts
    if "gnss" in aids and ds.gnss is not None:
        model = GnssModel(suite.site.origin_rad(), suite.position.sigma_m if suite.position else 1.0)
        g = ds.gnss
        p = model.to_ned(g["lat_deg"], g["lon_deg"], g["alt_m"])
        sig = g["sigma_m"] if "sigma_m" in g else np.full(len(g), np.nan)
        items.extend((float(tm), model.aid(pi, si)) for tm, pi, si in zip(g.t, p, sig) if inside(tm))
        stats["gnss"] = StreamCounts(len(g))
    if "position" in aids and ds.position is not None:
        pos = ds.position
        s0 = suite.position.sigma_m if suite.position else 1.0
        sig = pos["sigma_m"] if "sigma_m" in pos else np.full(len(pos), s0)
        items.extend((float(tm), PositionAid(pi, si * si)) for tm, pi, si in zip(pos.t, pos[["n", "e", "d"]], sig)
                     if inside(tm))
        stats["position"] = StreamCounts(len(pos))
    items.sort(key=lambda ta: ta[0])
    return items, stats, tags


@dataclasses.dataclass
class TagCorners:
    """Accepted tag detections as the factor graphs' corner factors: per detected tag its time
    ``t``, ``camera`` number, corners ``z`` (n x 8 pixels), their known points ``points`` (n x 4 x 3,
    NED) and covariance ``R`` (n x 8 x 8); ``model`` holds the packed cameras."""

    t: np.ndarray
    camera: np.ndarray
    z: np.ndarray
    points: np.ndarray
    R: np.ndarray
    model: TagCornerModel

    def __len__(self) -> int:
        return self.t.size


def collect_tag_corners(ds: Dataset, t_min: float = -math.inf, t_max: float = math.inf):
    """``(corners, counts)``: the :class:`TagCorners` of ``tag_detections`` with
    ``t_min <= t <= t_max`` (None without the stream or ``[tags]``) and their
    :class:`~vanav.runstats.StreamCounts` (a tag of no bundle of the suite is ``unknown_tag``, a
    camera the suite lacks ``unknown_camera``, corners off the image ``off_image``, four that are no
    tag's (wrong order, collapsed) ``bad_quad``). No distance test: a tag's corners carry the
    information its geometry gives, and their noise is that of the pixels."""
    td = ds.tag_detections
    if td is None or ds.suite.tags is None or len(td) == 0:
        return None, None
    model = TagCornerModel.from_suite(ds.suite)
    cam = td["camera"].astype(np.int64) if "camera" in td else np.zeros(len(td), dtype=np.int64)
    ids = td["id"].astype(np.int64)
    counts = StreamCounts(len(td), {r: 0 for r in CORNER_REJECT_REASONS})
    uv8 = td[list(TAG_CORNER_COLUMNS)]
    why = model.reject_reasons(ids, cam, uv8.reshape(-1, 4, 2))
    for r in CORNER_REJECT_REASONS:
        counts.rejected[r] += int(np.sum(why == r))
    keep = why == ""
    t = td.t
    keep &= (t >= t_min - 1e-9) & (t <= t_max + 1e-9)
    idx = np.flatnonzero(keep)
    R = np.stack([model.covariance(c) for c in range(model.cameras.shape[0])])[cam[idx]]
    pts = np.array([model.points[i] for i in ids[idx].tolist()]).reshape(-1, 4, 3)
    return TagCorners(t[idx].copy(), cam[idx], uv8[idx], pts, R, model), counts


@dataclasses.dataclass
class TagPoses6:
    """Accepted bundle poses as 6-DoF body poses (the factor graphs' ``full-pose`` factor): time
    ``t``, NED position ``p`` (n x 3), attitude ``R_bn`` (n x 3 x 3) and the covariance ``cov``
    (n x 6 x 6) over ``[dp_n, dtheta]`` (body-frame attitude error)."""

    t: np.ndarray
    p: np.ndarray
    R_bn: np.ndarray
    cov: np.ndarray
    camera: np.ndarray | None = None  # the camera number of each (None: the first camera's)

    def __len__(self) -> int:
        return self.t.size


def collect_tag_poses(ds: Dataset, use_front_end_cov: bool = True, t_min: float = -math.inf, t_max: float = math.inf):
    """``(poses, counts)``: the bundle poses Algorithm 1 accepts as :class:`TagPoses6` (with the
    front end's covariance when ``use_front_end_cov`` and ``tag_pose.csv`` carries it, else the
    suite's ``sigma_pos_m`` and ``sigma_yaw_deg`` on every axis) and the stream's counts, as
    :func:`collect_measurements` counts them; ``(None, None)`` without tag poses."""
    tp = ds.tag_pose
    site = tag_model(ds) if tp is not None else None
    if site is None:
        return None, None
    counts = StreamCounts(len(tp), {"too_few_tags": 0, "too_far": 0})
    key = np.column_stack([bundle_column(tp), camera_column(tp)])
    use = []
    for i, row in enumerate(tp.data):
        why = site.reject_reason(row[1:4], int(row[8]), key[i, 0], key[i, 1])
        if why:
            counts.rejected[why] = counts.rejected.get(why, 0) + 1
        elif t_min - 1e-9 <= row[0] <= t_max + 1e-9:
            use.append(i)
    use = np.asarray(use, dtype=np.int64)
    has_cov = "cov_x_x" in tp and use_front_end_cov
    n = use.size
    p, R_bn, cov = np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros((n, 6, 6))
    R_ct = quat_to_rot(unit_quaternions(tp.data[use, 4:8])) if n else np.zeros((0, 3, 3))
    for b, c in np.unique(key[use], axis=0) if n else ():
        m = (key[use, 0] == b) & (key[use, 1] == c)
        model = site.bundle(b, c)
        p[m], R_bn[m] = model.body_pose(R_ct[m], tp.data[use[m], 1:4])
        if has_cov:
            C = np.zeros((int(m.sum()), 6, 6))
            C[:, _IU6[0], _IU6[1]] = tp.data[use[m], 9:30]
            C = C + np.swapaxes(np.triu(C, 1), -1, -2)
            cov[m] = model.body_pose_covariance(R_ct[m], C)
        else:
            cov[m] = np.diag([model.sigma_pos_m**2] * 3 + [model.sigma_yaw_rad**2] * 3)
    return TagPoses6(tp.t[use].copy(), p, R_bn, cov, key[use, 1].astype(np.int64)), counts


class Events:
    """Aids packed into the arrays the compiled kernels read (the MEKF's update, the factor
    graphs' measurement factors): one row per aid, ``z`` and ``R`` padded to 3 (unit variance
    beyond the aid's dimension), ``gate`` the chi-square threshold (0: none), ``nis`` and
    ``status`` filled by the consumer."""

    def __init__(self, n: int):
        self.typ = np.zeros(n, dtype=np.int64)
        self.z = np.zeros((n, 3))
        self.R = np.zeros((n, 3, 3))
        self.lever = np.zeros((n, 3))
        self.Rd = np.tile(np.eye(3), (n, 1, 1))
        self.flag = np.zeros(n, dtype=np.int64)
        self.absolute = np.zeros(n, dtype=np.bool_)
        self.gate = np.zeros(n)
        self.nis = np.full(n, np.nan)
        self.status = np.zeros(n, dtype=np.int64)
        self.sensor: list[str] = [""] * n
        self.dim = np.zeros(n, dtype=np.int64)

    def put(self, i: int, aid: Aid, gate: float, imu_present: bool = True) -> None:
        d = aid.dim
        self.typ[i] = aid.typ
        self.z[i, :d] = aid.z
        self.R[i, :d, :d] = aid.R
        for k in range(d, 3):
            self.R[i, k, k] = 1.0
        self.lever[i] = aid.lever_arm
        self.Rd[i] = aid.R_d
        self.flag[i] = aid.kernel_flag(imu_present)
        self.absolute[i] = aid.absolute
        self.gate[i] = gate
        self.sensor[i] = aid.name
        self.dim[i] = d

    @classmethod
    def pack(cls, aids, gates=None) -> "Events":
        """Every aid of ``aids`` packed in order (``gates``: one threshold per aid, default none)."""
        ev = cls(len(aids))
        for i, aid in enumerate(aids):
            ev.put(i, aid, 0.0 if gates is None else gates[i])
        return ev

    def args(self):
        return (self.typ, self.z, self.R, self.lever, self.Rd, self.flag, self.absolute, self.gate)


def mode_labels(t: np.ndarray, sensor: Sequence[str], t_meas: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """The ``mode`` of each instant ``t``: the first of ``tag``, ``gnss``, ``position``, ``dvl``
    with a measurement (sensor names ``sensor``, used at times ``t_meas``) within the last second,
    else ``ins``. Rows where ``base`` says ``dead-reckoning`` keep it."""
    t = np.asarray(t, dtype=float)
    labels = np.full(t.size, "ins", dtype=object)
    sensor = np.asarray(sensor, dtype=object)
    key = np.array(["tag" if s.startswith("tag") else s for s in sensor], dtype=object)
    t_meas = np.asarray(t_meas, dtype=float)
    for k in reversed(_AIDED):  # later assignments take precedence
        tm = np.unique(t_meas[key == k]) if key.size else np.zeros(0)
        if tm.size == 0:
            continue
        j = np.searchsorted(tm, t, side="right") - 1
        recent = (j >= 0) & (t - tm[np.clip(j, 0, None)] <= 1.0)
        labels[recent] = k
    if base is not None:
        dr = np.asarray(base) == "dead-reckoning"
        labels[dr] = "dead-reckoning"
    return labels.astype(str)
