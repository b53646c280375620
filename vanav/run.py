"""``vanav.run``: one dataset through one backend, the same call for every backend."""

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
    trajectory to start the batch from)."""
    if backend == "mekf":
        from vanav.filters import run_mekf

        return run_mekf(ds, progress=progress, **options)
    if backend == "fixed-lag":
        from vanav.graph import run_fixed_lag

        return run_fixed_lag(ds, progress=progress, **options)
    if backend == "batch":
        from vanav.graph import run_batch

        return run_batch(ds, progress=progress, **options)
    raise InputError(f"unknown backend {backend!r} (available: {', '.join(BACKENDS)})")
