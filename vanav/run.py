"""``vanav.run``: one dataset through one backend, the same call for every backend.

This is where backends are composed: the batch smoother's default initial guess is the MEKF's
trajectory, so ``run(ds, "batch")`` runs the MEKF first and passes it on (the backends
themselves never import each other). It is also where an IMU gap longer than ``[imu] max_gap_s``
is handled, the same for every backend: no estimator integrates across it; the estimate restarts
after it (from the reference where there is one, else from the state before the gap with its
uncertainty grown by what the gap allows), and the rows of the first second say ``restart``.
Rows without a finite estimate are labelled ``invalid`` and counted, never passed off as valid.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from vanav.dataset import Dataset
from vanav.errors import DataWarning, InputError
from vanav.geometry import quat_to_euler
from vanav.measurements import imu_segments
from vanav.suite import DvlConfig, InitialStateConfig
from vanav.trajectory import Trajectory

__all__ = ["run", "check_backend_settings", "BACKENDS"]

#: ``mekf`` (the real-time filter), ``fixed-lag`` (iSAM2 fixed-lag smoother, its online output),
#: ``batch`` (the full-batch smoother, initialised from the MEKF)
BACKENDS = ("mekf", "fixed-lag", "batch")


def run(ds: Dataset, backend: str = "mekf", progress: bool = False, **options) -> Trajectory:
    """Estimate the mission with ``backend``; ``options`` go to the backend (``config=`` a
    :class:`~vanav.filters.MekfConfig` or :class:`~vanav.graph.GraphConfig`; ``init=`` a
    trajectory to start the batch from, by default the MEKF's, whose run time then counts in the
    batch's ``run_time_s``)."""
    if backend not in BACKENDS:
        raise InputError(f"unknown backend {backend!r} (available: {', '.join(BACKENDS)})")
    if not isinstance(ds, Dataset):
        raise InputError(f"vanav.run: expected a Dataset (vanav.load(path) or vanav.simulate(...) makes one), "
                         f"got {type(ds).__name__}")
    from vanav.integrity import DriftModel, IntegrityConfig

    hold = 0.0  # the MEKF holds the DVL's velocity between pings in dead reckoning: its error grows
    if backend == "mekf":
        from vanav.filters import MekfConfig

        hold = (options.get("config") or MekfConfig.from_suite(ds.suite)).hold_psd
    integrity = (DriftModel.from_dataset(ds, hold), IntegrityConfig.from_suite(ds.suite))
    spans = imu_segments(ds)
    if len(spans) == 1:
        return _with_integrity(_marked_invalid(_run_one(ds, backend, progress, options), ds.name), integrity)
    parts: list[Trajectory] = []
    for t0, t1 in spans:
        seg = ds.between(t0, t1)
        if len(seg.imu) < 2:
            warnings.warn(f"{ds.name}: {len(seg.imu)} IMU sample(s) at t = {t0:.3f} s between gaps longer than "
                          f"[imu] max_gap_s = {ds.suite.imu.max_gap_s:g} s: not estimated", DataWarning, stacklevel=2)
            continue
        why = ""
        if parts:
            gap = t0 - float(parts[-1].t[-1])
            seg, source = _restarted(seg, parts[-1], gap)
            why = f"t = {t0:.3f} s after an IMU gap of {gap:.3f} s (longer than [imu] max_gap_s = " \
                  f"{ds.suite.imu.max_gap_s:g} s): restarted from {source}"
            warnings.warn(f"{ds.name}: {why}", DataWarning, stacklevel=2)
        tr = _run_one(seg, backend, progress, options)
        if why:
            tr.stats.restarts.insert(0, why)
            _label_restart(tr)
        parts.append(tr)
    if not parts:
        raise InputError(f"{ds.name}: no stretch of two or more IMU samples between gaps")
    return _with_integrity(_marked_invalid(Trajectory.concatenate(parts), ds.name), integrity)


def _with_integrity(tr: Trajectory, integrity: tuple) -> Trajectory:
    """The trust time, predicted when asked (:meth:`Trajectory.trust`), for the estimate and its variants."""
    for t in (tr, *tr.variants.values()):
        t.integrity_model = integrity
    return tr


def check_backend_settings(suite) -> None:
    """Build every backend's settings from the suite (``[mekf]``, ``[graph]``): an error names the
    key, as a run would, without running (the backends load here: numba, GTSAM)."""
    from vanav.filters import MekfConfig
    from vanav.graph import GraphConfig

    from vanav.integrity import IntegrityConfig

    MekfConfig.from_suite(suite)
    GraphConfig.from_suite(suite)
    IntegrityConfig.from_suite(suite)


def _run_one(ds: Dataset, backend: str, progress: bool, options: dict) -> Trajectory:
    # the backends load on first use: each pulls in numba kernels, the graphs GTSAM
    if backend == "mekf":
        from vanav.filters import run_mekf

        return run_mekf(ds, progress=progress, **options)
    if backend == "fixed-lag":
        from vanav.graph import run_fixed_lag

        return run_fixed_lag(ds, progress=progress, **options)
    from vanav.graph import GraphConfig, run_batch

    cfg = options.get("config") or GraphConfig.from_suite(ds.suite)
    if options.get("init") is not None or cfg.init != "mekf":
        return run_batch(ds, progress=progress, **options)
    from vanav.filters import run_mekf

    init = run_mekf(ds)
    traj = run_batch(ds, progress=progress, **{**options, "init": init})
    traj.stats.timings_s["initial_guess"] += init.stats.run_time_s
    traj.stats.run_time_s += init.stats.run_time_s
    return traj


def _restarted(seg: Dataset, before: Trajectory, gap: float) -> tuple[Dataset, str]:
    """The stretch after a long gap, with what it starts from: the reference where there is one
    (as any mission), else the last estimate before the gap with its 1-sigma grown by the largest
    motion the gap allows (the DVL's speed limit for position and velocity, any heading)."""
    if seg.truth is not None:
        return seg, "the reference (truth)"
    init = seg.suite.initial_state or InitialStateConfig()
    x, sig = before.x[-1], before.sigma[-1]
    v_max = (seg.suite.dvl or DvlConfig()).max_speed_m_s
    rpy = np.degrees(quat_to_euler(x[9:13]))
    sig_rpy = np.degrees(sig[6:9])
    state = dataclasses.replace(
        init, t_s=float(seg.imu.t[0]), p_n_m=tuple(map(float, x[0:3])), v_n_m_s=tuple(map(float, x[3:6])),
        rpy_deg=tuple(map(float, rpy)), b_acc=tuple(map(float, x[6:9])), b_gyro=tuple(map(float, x[13:16])),
        sigma_p_m=float(min(1e4, math.hypot(float(np.max(sig[0:3])), v_max * gap))),
        sigma_v_m_s=float(min(100.0, max(float(np.max(sig[3:6])), v_max))),
        sigma_rpy_deg=(float(min(180.0, sig_rpy[0] + 5.0)), float(min(180.0, sig_rpy[1] + 5.0)), 180.0))
    return dataclasses.replace(seg, suite=seg.suite.replace(initial_state=state)), \
        "the estimate before the gap, its uncertainty grown by the gap"


def _label_restart(tr: Trajectory) -> None:
    mode = np.asarray(tr.mode, dtype=object)
    mode[tr.t - tr.t[0] <= 1.0] = "restart"
    tr.mode = mode.astype(str)
    for v in tr.variants.values():
        _label_restart(v)


def _marked_invalid(tr: Trajectory, name: str) -> Trajectory:
    """Rows without a finite estimate (state or 1-sigma) labelled ``invalid``; the trajectory's
    own are counted in its statistics (a variant such as the smoothed one shares them, and is
    only labelled)."""
    tr.stats.invalid_rows = _label_invalid(tr, name)
    for v in tr.variants.values():
        _label_invalid(v, name)
    return tr


def _label_invalid(tr: Trajectory, name: str) -> int:
    bad = ~(np.all(np.isfinite(tr.x), axis=1) & np.all(np.isfinite(tr.sigma), axis=1))
    if np.any(bad):
        mode = np.asarray(tr.mode, dtype=object)
        mode[bad] = "invalid"
        tr.mode = mode.astype(str)
        i = np.flatnonzero(bad)
        warnings.warn(f"{name}: {tr.backend}: {bad.sum()} row(s) without a finite estimate, labelled invalid "
                      f"(t = {tr.t[i[0]]:.3f} .. {tr.t[i[-1]]:.3f} s)", DataWarning, stacklevel=4)
    return int(bad.sum())
