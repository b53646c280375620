"""Batch replay of a Dataset through the MEKF (``vanav.run(ds, backend="mekf")``).

The same compiled core as :class:`~vanav.filters.mekf.Mekf` runs over every IMU sample; the
aids are built by the shared sensor models (acceptance rules included) and packed once.
A measurement at time ``t`` is applied at the first IMU sample at or after ``t`` (within one
IMU interval), stacked with the other aids of that sample (eq. (28)).
"""

from __future__ import annotations

import math
import time

import numpy as np

from vanav.dataset import Dataset
from vanav.errors import InputError
from vanav.geometry import euler_to_quat, quat_to_rot, rot_to_euler
from vanav.models import DvlModel, GnssModel, GravityAid, ImuModel, PositionAid, TagBundleModel
from vanav.trajectory import Trajectory

from vanav.filters import _core as core
from vanav.filters.mekf import MODE_NAMES, Events, MekfConfig, initial_covariance

__all__ = ["run_mekf", "initial_state"]

_PRIORITY = {"tag_position": 0, "tag_heading": 1, "gnss": 2, "position": 3, "gravity": 4, "dvl": 5}


def _quat_rows(q):
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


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
        q = _quat_rows(tr[["qw", "qx", "qy", "qz"]][i])
        return k0, np.concatenate([pv, np.zeros(3), q, np.zeros(3)]), "truth"
    if ds.tag_pose is not None and tags is not None:
        tp = ds.tag_pose
        for row in tp.data:
            if tags.reject_reason(row[1:4], int(row[8])) is None:
                k0 = int(np.searchsorted(t, row[0] - 1e-9))
                if k0 >= t.size:
                    break
                p, R = tags.body_pose(quat_to_rot(_quat_rows(row[4:8])), row[1:4])
                yaw = rot_to_euler(R)[2]
                g = -f_b[k0] / np.linalg.norm(f_b[k0])  # gravity direction in the body frame
                roll, pitch = math.atan2(g[1], g[2]), -math.asin(np.clip(g[0], -1, 1))
                q = euler_to_quat(roll, pitch, yaw)
                return k0, np.concatenate([p, np.zeros(6), q, np.zeros(3)]), "tag"
    raise InputError(f"{ds.name}: no initial state (give [initial_state] in suite.toml, truth.csv or accepted tag poses)")


def _collect_aids(ds: Dataset, cfg: MekfConfig, t_imu: np.ndarray, k0: int, stats: dict):
    """(imu index, aid) pairs for every usable measurement, and the rejection counts."""
    suite = ds.suite
    items = []

    def index_of(tm):
        return np.searchsorted(t_imu, tm - 1e-9)

    if "dvl" in cfg.aids and ds.dvl is not None and suite.dvl is not None:
        dvl = DvlModel.from_config(suite.dvl)
        tab = ds.dvl
        alt = tab["altitude"] if "altitude" in tab else np.full(len(tab), np.nan)
        vel = tab[["vx", "vy", "vz"]]
        ks = index_of(tab.t)
        counts = {"total": len(tab), "no_bottom_lock": 0, "over_speed": 0, "altitude": 0}
        for i in range(len(tab)):
            why = dvl.reject_reason(vel[i], bool(tab["valid"][i]), alt[i])
            if why:
                counts[why] += 1
                continue
            if k0 <= ks[i] < t_imu.size:
                items.append((int(ks[i]), dvl.aid(vel[i])))
        stats["dvl"] = counts
    tags = None
    if suite.tags is not None:
        tags = TagBundleModel.from_config(suite.tags, suite.camera)
    if "tags" in cfg.aids and ds.tag_pose is not None and tags is not None:
        tp = ds.tag_pose
        has_cov = "cov_x_x" in tp
        iu = np.triu_indices(6)
        ks = index_of(tp.t)
        counts = {"total": len(tp), "too_few_tags": 0, "too_far": 0}
        for i, row in enumerate(tp.data):
            why = tags.reject_reason(row[1:4], int(row[8]))
            if why:
                counts[why] += 1
                continue
            if not (k0 <= ks[i] < t_imu.size):
                continue
            cov = None
            if has_cov:
                cov = np.zeros((6, 6))
                cov[iu] = row[9:30]
                cov = cov + np.triu(cov, 1).T
            R_ct = quat_to_rot(_quat_rows(row[4:8]))
            for aid in tags.aids(R_ct, row[1:4], cov, use_front_end_cov=cfg.use_front_end_cov and has_cov,
                                 gradient=cfg.heading_gradient):
                items.append((int(ks[i]), aid))
        stats["tags"] = counts
    if "gnss" in cfg.aids and ds.gnss is not None:
        model = GnssModel(suite.site.origin_rad(), suite.position.sigma_m if suite.position else 1.0)
        g = ds.gnss
        p = model.to_ned(g["lat_deg"], g["lon_deg"], g["alt_m"])
        sig = g["sigma_m"] if "sigma_m" in g else np.full(len(g), np.nan)
        for k, pi, si in zip(index_of(g.t), p, sig):
            if k0 <= k < t_imu.size:
                items.append((int(k), model.aid(pi, si)))
        stats["gnss"] = {"total": len(g)}
    if "position" in cfg.aids and ds.position is not None:
        pos = ds.position
        s0 = suite.position.sigma_m if suite.position else 1.0
        sig = pos["sigma_m"] if "sigma_m" in pos else np.full(len(pos), s0)
        for k, pi, si in zip(index_of(pos.t), pos[["n", "e", "d"]], sig):
            if k0 <= k < t_imu.size:
                items.append((int(k), PositionAid(pi, si * si)))
        stats["position"] = {"total": len(pos)}
    if cfg.gravity_aid != "never":
        ks = sorted({k for k, a in items if (a.absolute or cfg.gravity_aid == "always")})
        items.extend((k, GravityAid(cfg.gravity_sigma**2)) for k in ks)
    items.sort(key=lambda ka: (ka[0], _PRIORITY.get(ka[1].name, 9)))
    return items, tags


def _complete_suite(ds: Dataset) -> Dataset:
    """A stream without its suite section would be ignored silently: use the section's defaults
    instead and say so."""
    import dataclasses
    import warnings

    from vanav.errors import DataWarning
    from vanav.suite import DvlConfig, TagsConfig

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


def run_mekf(ds: Dataset, config: MekfConfig | None = None, progress: bool = False) -> Trajectory:
    """Replay a whole mission through the MEKF; returns the trajectory at every IMU sample."""
    wall0 = time.perf_counter()
    ds = _complete_suite(ds)
    cfg = config or MekfConfig.from_suite(ds.suite)
    imu = ImuModel.from_config(ds.suite.imu)
    t_imu = np.ascontiguousarray(ds.imu.t)
    f_b, w_b = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    f_b, w_b = np.ascontiguousarray(f_b), np.ascontiguousarray(w_b)
    tags = TagBundleModel.from_config(ds.suite.tags, ds.suite.camera) if ds.suite.tags else None
    k0, x0, init_source = initial_state(ds, tags, f_b)
    stats: dict = {"initialised_from": init_source}
    items, _ = _collect_aids(ds, cfg, t_imu, k0, stats)

    ev = Events(len(items))
    ev_k = np.empty(len(items), dtype=np.int64)
    for i, (k, aid) in enumerate(items):
        ev.put(i, aid, cfg.gate_threshold(aid.name, aid.dim))
        ev_k[i] = k - k0

    from vanav.earth import gravity

    g = float(gravity(ds.suite.site.latitude_rad))
    P0 = initial_covariance(ds.suite.initial_state)
    x = x0.astype(float).copy()
    P = P0.copy()
    vhold = np.zeros(3)
    st = np.zeros(core.N_ST)
    t = t_imu[k0:]
    st[core.S_LAST_ABS] = t[0]
    cfgv = MekfConfig.mark_diagonal(cfg.cfg_array(imu.t_acc_s, imu.t_gyro_s, g, True), imu.Q_continuous())
    n = t.size
    out_x = np.empty((n, 16))
    out_sig = np.empty((n, 9))
    out_mode = np.empty(n, dtype=np.int64)
    out_ppa = np.empty((n, 6, 6))
    gaps = core.replay_core(t, f_b[k0:], w_b[k0:], x, P, P0, vhold, st, imu.Q_continuous(), cfgv, ev_k, *ev.args(),
                            ev.nis, ev.status, out_x, out_sig, out_mode, out_ppa, cfg.max_imu_dt_s)

    nis: dict = {}
    sensors = np.array(ev.sensor, dtype=object)
    stats["gated"], stats["updates"] = {}, {}
    for name in sorted(set(ev.sensor)):
        mine = sensors == name
        seen = mine & (ev.status != core.EV_UNUSED) & (ev.status != core.EV_HOLD)
        nis[name] = (t[ev_k[seen]], ev.nis[seen], ev.status[seen] == core.EV_ACCEPTED)
        stats["gated"][name] = int(np.sum(mine & (ev.status == core.EV_GATED)))
        stats["updates"][name] = int(np.sum(mine & (ev.status == core.EV_ACCEPTED)))
    stats["dead_reckoning_holds"] = int(np.sum(ev.status == core.EV_HOLD))
    stats["covariance_resets"] = int(st[core.S_N_RESETS])
    stats["covariance_repairs"] = int(st[core.S_N_REPAIRS])
    stats["imu_gaps_bridged"] = int(gaps)
    stats["imu_samples"] = int(n)
    stats["run_time_s"] = time.perf_counter() - wall0
    mode_names = np.array(MODE_NAMES, dtype=object)[out_mode]
    # label INS instants by what aided them most recently: tag/gnss/position or dvl
    return Trajectory(t.copy(), out_x, out_sig, _mode_labels(mode_names, t, items, k0), "mekf", out_ppa,
                      ds.t0_ns, stats, nis)


def _mode_labels(mode_names: np.ndarray, t: np.ndarray, items, k0: int) -> np.ndarray:
    """``dead-reckoning`` in dropout; otherwise ``tag``/``gnss``/``position`` if such an aid came
    within the last second, else ``dvl`` if a DVL sample did, else ``ins``."""
    labels = np.array(mode_names, dtype=object)
    last = {"tag": -np.inf, "gnss": -np.inf, "position": -np.inf, "dvl": -np.inf}
    by_k: dict[int, set] = {}
    for k, aid in items:
        key = "tag" if aid.name.startswith("tag") else aid.name
        if key in last:
            by_k.setdefault(k - k0, set()).add(key)
    for k in range(t.size):
        for key in by_k.get(k, ()):
            last[key] = t[k]
        if labels[k] == "dead-reckoning":
            continue
        recent = [key for key in ("tag", "gnss", "position", "dvl") if t[k] - last[key] <= 1.0]
        labels[k] = recent[0] if recent else "ins"
    return labels.astype(str)

