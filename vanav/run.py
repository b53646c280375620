"""``vanav.run``: one dataset through one backend, the same call for every backend."""

from __future__ import annotations

from vanav.dataset import Dataset
from vanav.errors import InputError
from vanav.trajectory import Trajectory

__all__ = ["run", "BACKENDS"]

BACKENDS = ("mekf",)


def run(ds: Dataset, backend: str = "mekf", **options) -> Trajectory:
    """Estimate the mission with ``backend``; ``options`` go to the backend (e.g. ``config=``)."""
    if backend == "mekf":
        from vanav.filters import run_mekf

        return run_mekf(ds, **options)
    if backend in ("fixed-lag", "batch"):
        raise InputError(f"backend {backend!r} is not available yet (available: {', '.join(BACKENDS)})")
    raise InputError(f"unknown backend {backend!r} (available: {', '.join(BACKENDS)})")
