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

import numpy as np

from vanav.dataset import Dataset
from vanav.errors import DataWarning, InputError
from vanav.geometry import euler_to_quat, quat_to_rot, rot_to_euler
from vanav.models import DvlModel, GnssModel, PositionAid, TagBundleModel
from vanav.suite import DvlConfig, TagsConfig

__all__ = ["initial_state", "complete_suite", "collect_measurements", "unit_quaternions", "STREAMS"]

#: the measurement streams a backend may use (``aids`` in ``[mekf]`` / ``[graph]``)
STREAMS = ("dvl", "tags", "gnss", "position")


def unit_quaternions(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def complete_suite(ds: Dataset) -> Dataset:
    """A stream without its suite section would be ignored silently: use the section's defaults
    instead and say so."""
    changes = {}
    if ds.dvl is not None and ds.suite.dvl is None:
        changes["dvl"] = DvlConfig()
        warnings.warn(f"{ds.name}: dvl data but no [dvl] section; using its defaults (lever arm 0, "
                      f"sigma {DvlConfig().sigma_m_s} m/s)", DataWarning, stacklevel=3)
    if ds.tag_pose is not None and ds.suite.tags is None:
        changes["tags"] = TagsConfig()
        warnings.warn(f"{ds.name}: tag poses but no [tags] section; using its defaults (psi_off "
                      f"{TagsConfig().psi_off_deg} deg, d_thres {TagsConfig().d_thres_m} m)", DataWarning, stacklevel=3)
    return dataclasses.replace(ds, suite=ds.suite.replace(**changes)) if changes else ds


def tag_model(ds: Dataset) -> TagBundleModel | None:
    return TagBundleModel.from_config(ds.suite.tags, ds.suite.camera) if ds.suite.tags else None


def initial_state(ds: Dataset, tags: TagBundleModel | None, f_b: np.ndarray) -> tuple[int, np.ndarray, str]:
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
        for row in tp.data:
            if tags.reject_reason(row[1:4], int(row[8])) is None:
                k0 = int(np.searchsorted(t, row[0] - 1e-9))
                if k0 >= t.size:
                    break
                p, R = tags.body_pose(quat_to_rot(unit_quaternions(row[4:8])), row[1:4])
                yaw = rot_to_euler(R)[2]
                g = -f_b[k0] / np.linalg.norm(f_b[k0])  # gravity direction in the body frame
                roll, pitch = math.atan2(g[1], g[2]), -math.asin(np.clip(g[0], -1, 1))
                q = euler_to_quat(roll, pitch, yaw)
                return k0, np.concatenate([p, np.zeros(6), q, np.zeros(3)]), "tag"
    raise InputError(f"{ds.name}: no initial state (give [initial_state] in suite.toml, truth.csv or accepted tag poses)")


def collect_measurements(ds: Dataset, aids=("dvl", "tags"), use_front_end_cov: bool = True,
                         heading_gradient: str = "exact", t_min: float = -math.inf, t_max: float = math.inf):
    """``(items, stats, tags)``: ``(t, aid)`` for every accepted measurement with ``t_min <= t <= t_max``
    in time order, the per-sensor counts (totals and rejections by reason) and the tag model.

    Acceptance is the shared models' (:meth:`DvlModel.reject_reason`, Algorithm 1 in
    :meth:`TagBundleModel.reject_reason`); a tag pose gives a position and a heading aid, with the
    front end's covariance when ``use_front_end_cov`` and ``tag_pose.csv`` carries it.
    """
    suite = ds.suite
    items: list = []
    stats: dict = {}

    def inside(tm):
        return t_min - 1e-9 <= tm <= t_max + 1e-9

    if "dvl" in aids and ds.dvl is not None and suite.dvl is not None:
        dvl = DvlModel.from_config(suite.dvl)
        tab = ds.dvl
        alt = tab["altitude"] if "altitude" in tab else np.full(len(tab), np.nan)
        vel = tab[["vx", "vy", "vz"]]
        counts = {"total": len(tab), "no_bottom_lock": 0, "over_speed": 0, "altitude": 0}
        for i, tm in enumerate(tab.t):
            why = dvl.reject_reason(vel[i], bool(tab["valid"][i]), alt[i])
            if why:
                counts[why] += 1
            elif inside(tm):
                items.append((float(tm), dvl.aid(vel[i])))
        stats["dvl"] = counts
    tags = tag_model(ds)
    if "tags" in aids and ds.tag_pose is not None and tags is not None:
        tp = ds.tag_pose
        has_cov = "cov_x_x" in tp
        iu = np.triu_indices(6)
        counts = {"total": len(tp), "too_few_tags": 0, "too_far": 0}
        use = []
        for i, row in enumerate(tp.data):
            why = tags.reject_reason(row[1:4], int(row[8]))
            if why:
                counts[why] += 1
            elif inside(row[0]):
                use.append(i)
        if use:  # the accepted ones, their chain evaluated at once
            rows = tp.data[use]
            cov = None
            if has_cov:
                cov = np.zeros((len(use), 6, 6))
                cov[:, iu[0], iu[1]] = rows[:, 9:30]
                cov = cov + np.swapaxes(np.triu(cov, 1), -1, -2)
            R_ct = quat_to_rot(unit_quaternions(rows[:, 4:8]))
            pairs = tags.aids_many(R_ct, rows[:, 1:4], cov, use_front_end_cov=use_front_end_cov and has_cov,
                                   gradient=heading_gradient)
            for tm, pair in zip(rows[:, 0].tolist(), pairs):
                items.append((tm, pair[0]))
                items.append((tm, pair[1]))
        stats["tags"] = counts
    if "gnss" in aids and ds.gnss is not None:
        model = GnssModel(suite.site.origin_rad(), suite.position.sigma_m if suite.position else 1.0)
        g = ds.gnss
        p = model.to_ned(g["lat_deg"], g["lon_deg"], g["alt_m"])
        sig = g["sigma_m"] if "sigma_m" in g else np.full(len(g), np.nan)
        items.extend((float(tm), model.aid(pi, si)) for tm, pi, si in zip(g.t, p, sig) if inside(tm))
        stats["gnss"] = {"total": len(g)}
    if "position" in aids and ds.position is not None:
        pos = ds.position
        s0 = suite.position.sigma_m if suite.position else 1.0
        sig = pos["sigma_m"] if "sigma_m" in pos else np.full(len(pos), s0)
        items.extend((float(tm), PositionAid(pi, si * si)) for tm, pi, si in zip(pos.t, pos[["n", "e", "d"]], sig)
                     if inside(tm))
        stats["position"] = {"total": len(pos)}
    items.sort(key=lambda ta: ta[0])
    return items, stats, tags
