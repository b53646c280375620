"""Compile vanav's numba kernels into their on-disk cache ahead of use (``vanav compile``).

The MEKF, the smoothers' linearisation, the fiducial reader and the live outputs are compiled
by numba the first time they run and cached beside their sources; from then on a process only
loads them. On a fresh install that first compilation is long, and it would otherwise fall on
the first mission (on the vehicle: right after power-on). :func:`compile_kernels` pays it up
front, each part by running a short simulated mission through
the code that uses it, so the kernels are compiled for exactly the argument types the backends
pass. Parts run in separate processes when ``jobs > 1``; :data:`PLAN` keeps the kernels that
two parts share in one process, so that no kernel is compiled twice at the same time.
"""

from __future__ import annotations

import subprocess
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor

__all__ = ["PARTS", "PLAN", "compile_kernels", "compile_part", "check_parts", "is_compiled"]

#: what can be compiled, in the order of :data:`PLAN`'s queues
PARTS = ("mekf", "streaming", "graph", "vision", "live")
#: the parts as two queues (one process each with two jobs): the MEKF replay and the streaming
#: step share the update kernel; the smoothers start from the IMU alone (no MEKF run) and the
#: vision and live kernels are their own
PLAN = (("mekf", "streaming"), ("graph", "vision", "live"))


def is_compiled() -> bool:
    """Whether the MEKF's replay kernel, the longest to compile, is in numba's cache already (a
    cheap look at its index file; True when that cannot be told, so that nobody is warned
    wrongly)."""
    try:
        from pathlib import Path

        from vanav.filters import _core

        return Path(_core.replay_core._cache._cache_file._index_path).is_file()
    except Exception:  # numba's cache layout is its own: unknown is "compiled"
        return True


def _mission():
    from vanav.sim import simulate

    return simulate("exp2", seed=0).between(40.0, 42.0)  # DVL and tag poses, with their corners


def compile_part(part: str) -> float:
    """Compile (or load) the kernels of ``part`` in this process; returns the seconds it took."""
    check_parts((part,))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a 2-s mission: its warnings are not the user's
        if part == "mekf":
            from vanav.integrity import Plan
            from vanav.run import run

            tr = run(_mission(), "mekf")
            tr.rows(slice(0, 1)).predict_integrity(*tr.integrity_model, plan=Plan.along(tr.t[:1], tr.v[:1, :2]))  # trust along a plan
        elif part == "streaming":
            from vanav.filters.realtime import warm_up
            from vanav.suite import default_suite

            warm_up(default_suite())
        elif part == "graph":
            from vanav.graph import GraphConfig
            from vanav.run import run

            ds = _mission()
            run(ds, "fixed-lag")
            run(ds, "batch", config=GraphConfig(init="imu"))
            run(ds, "batch", config=GraphConfig(init="imu", tag_factor="corners"))
        elif part == "vision":
            from vanav.sim.render import mission_frames
            from vanav.suite import default_suite
            from vanav.vision import detect_tags

            _, frame = next(mission_frames("exp2", default_suite(), 60.0, 60.1))
            detect_tags(frame)
        else:  # live
            from vanav.live.runtime import warm_outputs

            warm_outputs()
    return time.perf_counter() - t0


def _queue_in_process(parts: tuple[str, ...], on_done=None) -> dict[str, float]:
    """One queue of :data:`PLAN` in a fresh Python process (``python -m vanav.warm PART...``),
    ``on_done(part, seconds)`` as the process reports each part."""
    proc = subprocess.Popen([sys.executable, "-m", "vanav.warm", *parts], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    out = {}
    for line in proc.stdout:
        name, _, secs = line.strip().partition(" ")
        if name in parts:
            out[name] = float(secs)
            if on_done is not None:
                on_done(name, out[name])
    err = proc.stderr.read()
    if proc.wait() != 0:
        last = (err.strip().splitlines() or ["no message"])[-1]
        raise RuntimeError(f"compiling {', '.join(parts)} failed: {last}")
    return out


def check_parts(parts) -> None:
    """ValueError naming the first of ``parts`` that is not one of :data:`PARTS` (or none given)."""
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        raise ValueError(f"unknown part '{unknown[0] if unknown else ''}' (one of {', '.join(PARTS)})")


def compile_kernels(parts: tuple[str, ...] = PARTS, jobs: int = 1, on_done=None) -> dict[str, float]:
    """Compile the kernels of ``parts`` (all by default); returns the seconds each took (a load
    when the cache is already there), in the order of :data:`PARTS`. ``jobs > 1``: :data:`PLAN`'s
    queues in separate processes at once; ``on_done(part, seconds)`` is called as each part
    ends (from the queues' threads)."""
    check_parts(parts)
    queues = [q for q in (tuple(p for p in plan if p in parts) for plan in PLAN) if q]
    out: dict[str, float] = {}
    if jobs <= 1 or len(queues) == 1:
        for p in (p for q in queues for p in q):
            out[p] = compile_part(p)
            if on_done is not None:
                on_done(p, out[p])
    else:
        with ThreadPoolExecutor(max_workers=min(jobs, len(queues))) as pool:
            for res in pool.map(lambda q: _queue_in_process(q, on_done), queues):
                out.update(res)
    return {p: out[p] for p in PARTS if p in out}


if __name__ == "__main__":  # one queue, from compile_kernels(jobs > 1)
    for _p in sys.argv[1:]:
        print(_p, f"{compile_part(_p):.3f}", flush=True)
