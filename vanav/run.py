"""``vanav.run``: one dataset through one backend, the same call for every backend.

This is where backends are composed: the batch smoother's default initial guess is the MEKF's
trajectory, so ``run(ds, "batch")`` runs the MEKF first and passes it on (the backends
themselves never import each other).
"""

from __future__ import annotations


from vanav.dataset import Dataset
from vanav.errors import InputError
from vanav.trajectory import Trajectory

__all__ = ["run", "BACKENDS"]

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
