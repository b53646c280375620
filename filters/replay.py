"""Batch replay of a Dataset through the MEKF (``vanav.run(ds, backend="mekf")``).

The same compiled core as :class:`~vanav.filters.mekf.Mekf` runs over every IMU sample; the
aids are built by the shared sensor models (acceptance rules included) and packed once.
A measurement at time ``t`` is applied at the first IMU sample at or after ``t`` (within one
IMU interval), stacked with the other aids of that sample (eq. (28)).
"""

from __future__ import annotations

import time

import numpy as np

from vanav.dataset import Dataset
from vanav.earth import gravity
from vanav.measurements import Events, collect_measurements, initial_state, prepare, mode_labels, tag_model
from vanav.models import GravityAid, ImuModel
from vanav.models.dvl import calibration_sigmas as dvl_calibration_sigmas
from vanav.runstats import MekfStats, NisSeries
from vanav.trajectory import Trajectory

from vanav.filters import _core as core
from vanav.filters.mekf import MODE_NAMES, MekfConfig, initial_covariance
from vanav.filters.realtime import PRIORITY

__all__ = ["run_mekf", "schedule_aids", "initial_state", "stream_mekf"]



def schedule_aids(ds: Dataset, cfg: MekfConfig, t_imu: np.ndarray, k0: int = 0, measurements=None):
    """``(items, counts)``: ``(imu index, aid)`` pairs for every usable measurement, at the first
    IMU sample at or after its time and from sample ``k0`` on, with the gravity aids stacked with
    them, in the order the filter stacks them; and the acceptance counts per stream. Feeding each
    sample's aids to :meth:`Mekf.step` reproduces :func:`run_mekf`. ``measurements``: what
    :func:`~vanav.measurements.collect_measurements` returned for ``cfg``, if already at hand."""
    meas, counts, _ = measurements or collect_measurements(ds, cfg.aids, cfg.use_front_end_cov, cfg.heading_gradient)
    ks = np.searchsorted(t_imu, np.array([tm for tm, _ in meas]) - 1e-9) if meas else np.zeros(0, dtype=np.int64)
    items = [(int(k), aid) for k, (_, aid) in zip(ks, meas) if k0 <= k < t_imu.size]
    if cfg.gravity_aid != "never":
        kk = sorted({k for k, a in items if (a.absolute or cfg.gravity_aid == "always")})
        items.extend((k, GravityAid(cfg.gravity_sigma**2)) for k in kk)
    items.sort(key=lambda ka: (ka[0], PRIORITY.get(ka[1].name, 9)))
    return items, counts


def run_mekf(ds: Dataset, config: MekfConfig | None = None, progress: bool = False) -> Trajectory:
    """Replay a whole mission through the MEKF; returns the trajectory at every IMU sample."""
    wall0 = time.perf_counter()
    ds = prepare(ds)
    cfg = config or MekfConfig.from_suite(ds.suite)
    imu = ImuModel.from_config(ds.suite.imu)
    t_imu = np.ascontiguousarray(ds.imu.t)
    f_b, w_b = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    f_b, w_b = np.ascontiguousarray(f_b), np.ascontiguousarray(w_b)
    tags = tag_model(ds)
    k0, x0, init_source = initial_state(ds, tags, f_b)
    stats = MekfStats(backend="mekf", initialised_from=init_source, input_faults=[f.message() for f in ds.faults],
                      gates_set=tuple(sorted(k for k, p in cfg.gates.items() if p is not None)))
    measurements = collect_measurements(ds, cfg.aids, cfg.use_front_end_cov, cfg.heading_gradient)
    t_imu, f_b, w_b, real = _instants_in_gaps(t_imu, f_b, w_b, [tm for tm, _ in measurements[0]], cfg.max_imu_dt_s)
    k0 = int(np.searchsorted(t_imu, ds.imu.t[k0]))
    items, stats.streams = schedule_aids(ds, cfg, t_imu, k0, measurements)

    aids = [aid for _, aid in items]
    ev = Events.pack(aids, [cfg.gate_threshold(a.name, a.dim) for a in aids])
    ev_k = np.array([k for k, _ in items], dtype=np.int64) - k0

    g = float(gravity(ds.suite.site.latitude_rad))
    P0 = initial_covariance(ds.suite.initial_state)
    x = x0.astype(float).copy()
    P = P0.copy()
    vhold = np.zeros(core.N_HOLD)
    st = np.zeros(core.N_ST)
    t = t_imu[k0:]
    st[core.S_LAST_ABS] = t[0]
    cfgv = MekfConfig.mark_diagonal(cfg.cfg_array(imu.t_acc_s, imu.t_gyro_s, g, True, dvl_calibration_sigmas(ds.suite)),
                                    imu.Q_continuous())
    n = t.size
    out_x = np.empty((n, 16))
    out_sig = np.empty((n, 9))
    out_mode = np.empty(n, dtype=np.int64)
    out_ppa = np.empty((n, 21))
    out_hb = np.empty((n, core.N_HB))  # what the trust time needs (core.record_heading_bias)
    gaps = core.replay_core(t, f_b[k0:], w_b[k0:], x, P, P0, vhold, st, imu.Q_continuous(), cfgv, ev_k, *ev.args(),
                            ev.nis, ev.status, out_x, out_sig, out_mode, out_ppa, out_hb, cfg.max_imu_dt_s,
                            cfg.gap_noise(imu.Q_continuous(), True))
    del f_b, w_b  # the replay's inputs, before the outputs' labels are made (memory on long missions)

    nis: dict[str, NisSeries] = {}
    sensors = np.array(ev.sensor, dtype=object)
    for name in sorted(set(ev.sensor)):
        mine = sensors == name
        seen = mine & (ev.status != core.EV_UNUSED) & (ev.status != core.EV_HOLD)
        dim = int(ev.dim[mine][0])
        nis[name] = NisSeries(t[ev_k[seen]], ev.nis[seen], ev.status[seen] == core.EV_ACCEPTED, dim)
        stats.gated[name] = int(np.sum(mine & (ev.status == core.EV_GATED)))
        stats.updates[name] = int(np.sum(mine & (ev.status == core.EV_ACCEPTED)))
    stats.dead_reckoning_holds = int(np.sum(ev.status == core.EV_HOLD))
    stats.beams_unused = int(np.sum((sensors == "dvl_beam") & (ev.status == core.EV_UNUSED)))
    stats.covariance_resets = int(st[core.S_N_RESETS])
    stats.covariance_repairs = int(st[core.S_N_REPAIRS])
    stats.imu_gaps_bridged = int(gaps)
    keep = real[k0:]  # the rows of the IMU samples (not of the instants added inside gaps)
    stats.imu_samples = int(keep.sum())
    stats.run_time_s = time.perf_counter() - wall0
    mode_names = np.array(MODE_NAMES, dtype=object)[out_mode]
    del out_mode
    # label INS instants by what aided them most recently: tag/gnss/position or dvl
    mode = mode_labels(t, ev.sensor, t[ev_k], base=mode_names)
    if not np.all(keep):
        t, out_x, out_sig, mode, out_ppa, out_hb = t[keep], out_x[keep], out_sig[keep], mode[keep], out_ppa[keep], out_hb[keep]
    # out_ppa: the packed rows of a CovarianceStack
    return Trajectory(t, out_x, out_sig, mode, "mekf", out_ppa, ds.t0_ns, stats, nis, heading_bias=out_hb)


def _instants_in_gaps(t: np.ndarray, f: np.ndarray, w: np.ndarray, t_meas, max_dt: float):
    """``(t, f, w, real)`` with an instant added at each measurement time inside an IMU gap
    (an interval longer than ``max_dt``, which the filter bridges holding the sample before it),
    so that such a measurement is applied at its own time along the bridge, not stacked with
    every other one of the gap at the sample after it; ``real`` marks the IMU's own samples."""
    real = np.ones(t.size, dtype=bool)
    gaps = np.flatnonzero(np.diff(t) > max_dt)
    if gaps.size == 0 or len(t_meas) == 0:
        return t, f, w, real
    tm = np.unique(np.asarray(t_meas, dtype=float))
    j = np.searchsorted(t, tm, side="right") - 1  # the sample at or before each measurement
    inside = (j >= 0) & (j < t.size - 1) & np.isin(j, gaps) & (tm > t[np.clip(j, 0, None)] + 1e-9) \
        & (tm < t[np.clip(j + 1, None, t.size - 1)] - 1e-9)
    if not np.any(inside):
        return t, f, w, real
    t2 = np.concatenate([t, tm[inside]])
    order = np.argsort(t2, kind="stable")
    held = np.concatenate([np.arange(t.size), j[inside]])[order]  # zero-order hold of the sample before
    return (np.ascontiguousarray(t2[order]), np.ascontiguousarray(f[held]), np.ascontiguousarray(w[held]),
            np.concatenate([real, np.zeros(int(inside.sum()), dtype=bool)])[order])


def stream_mekf(ds: Dataset, config: MekfConfig | None = None, every: int = 1):
    """The streaming filter (:class:`~vanav.filters.Mekf`) over a recorded dataset, one IMU sample
    at a time with its aids, as on the vehicle: yields ``(t, posterior x, posterior P, mode)``
    every ``every`` samples -- the full 15x15 covariance, biases included, which a trajectory
    does not keep. :func:`run_mekf` gives the same estimates compiled, faster."""
    from vanav.filters.mekf import Mekf

    cfg = config or MekfConfig.from_suite(ds.suite)
    imu = ImuModel.from_config(ds.suite.imu)
    f_b, w_b = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    k0, x0, _ = initial_state(ds, tag_model(ds), f_b)
    items, _ = schedule_aids(ds, cfg, ds.imu.t, k0)
    by_k: dict = {}
    for k, aid in items:
        by_k.setdefault(k, []).append(aid)
    m = Mekf.from_suite(ds.suite, x0, config=cfg, t0=ds.imu.t[k0])
    t = ds.imu.t
    for k in range(k0, t.size - 1):
        m.step(f_b[k], w_b[k], t[k + 1] - t[k], by_k.get(k, []))
        if (k - k0) % every == 0:
            yield t[k], m.posterior_x.copy(), m.posterior_P.copy(), m.mode
