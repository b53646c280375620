"""Timing helper shared by the benchmarks: the median wall time of several runs."""

from __future__ import annotations

import statistics
import time


def median_time(fn, repeat: int) -> float:
    """Median over ``repeat`` calls of ``fn()`` in seconds."""
    out = []
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)
