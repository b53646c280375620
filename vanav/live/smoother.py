"""The fixed-lag smoother alongside the MEKF, in a process of its own (``--backends mekf,fixed-lag``).

The runtime hands it what it hands the MEKF -- the start (and every restart) with its state and
1-sigma, each accepted body-frame IMU sample, each aid -- by appending to a queue, which costs the
IMU thread well under a microsecond; a pump thread sends the queue to the process in batches every
``batch_s`` and takes back each keyframe's estimate (:class:`vanav.graph.OnlineFixedLag`) and the
smoother's health. The process never holds up the MEKF: when it falls behind the data it skips
keyframes (see :class:`~vanav.graph.OnlineFixedLag`) and says so in its health.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
import time
from collections import deque

import numpy as np

from vanav.suite import Suite, suite_from_dict

__all__ = ["SmootherProcess"]


def _health(fl, behind_s: float) -> dict:
    st = fl.stats
    return {"keyframes": st.keyframes, "keyframes_skipped": st.keyframes_skipped, "too_late": st.too_late,
            "restarts": st.smoother_restarts, "behind_s": round(behind_s, 3),
            "nis_mean": {k: round(v, 3) for k, v in fl.nis_mean().items()}}


def _warm_up(suite) -> None:
    """A second of a resting vehicle through the smoother: its compiled kernels loaded before the
    mission's first sample."""
    from vanav.graph import OnlineFixedLag
    from vanav.models import DvlModel, PositionAid

    fl = OnlineFixedLag(suite, hold_s=0.0)
    x0 = np.zeros(16)
    x0[9] = 1.0
    fl.start(0.0, x0)
    f = np.array([0.0, 0.0, -9.81])
    dvl = DvlModel.from_config(suite.dvl) if suite.dvl is not None else None
    for k in range(int(suite.imu.rate_hz) + 1):
        t = k / suite.imu.rate_hz
        if k % 20 == 5:
            fl.add_aid(t, dvl.aid(np.zeros(3)) if dvl is not None else PositionAid(np.zeros(3), 1.0))
        fl.add_imu(t, f, np.zeros(3))
    fl.finish()


def _work(suite_dict: dict, inq, outq, hold_s: float, max_behind_s: float) -> None:
    """The process: feed an :class:`OnlineFixedLag` from ``inq``, put ``("kf", t, x, P)``,
    ``("health", dict)``, ``("error", line)`` and at the end ``("final", dict)`` on ``outq``."""
    from vanav.live.worker import ignore_stop_signals, orphaned

    ignore_stop_signals()
    from vanav.errors import InputError
    from vanav.graph import OnlineFixedLag

    suite = suite_from_dict(suite_dict, "live suite")
    try:
        _warm_up(suite)
    except (InputError, RuntimeError) as exc:
        outq.put(("error", str(exc).strip().splitlines()[0][:200]))
    outq.put(("ready",))
    fl = None
    starts = 0
    done: dict = {"keyframes": 0, "keyframes_skipped": 0, "too_late": 0, "restarts": 0}

    def on_kf(e):
        outq.put(("kf", e.t, e.x, e.P))

    def retire():
        nonlocal fl
        if fl is not None:
            fl.finish()
            h = _health(fl, 0.0)
            for key in done:
                done[key] += h[key]
            fl = None

    last_health = 0.0
    t_done = -np.inf
    try:
        while True:
            try:
                batch = [inq.get(timeout=0.5)]
            except queue.Empty:
                if orphaned():
                    return  # the runtime died without saying so: nothing to serve
                continue
            while True:  # everything that waits: the newest time in it tells how far behind we are
                try:
                    batch.append(inq.get_nowait())
                except queue.Empty:
                    break
            events = [e for b in batch for e in b]
            newest = max((e[1] for e in events if e[0] == "imu"), default=t_done)
            for e in events:
                kind = e[0]
                if kind == "imu":
                    if fl is not None:
                        fl.behind(newest)
                        fl.add_imu(e[1], e[2], e[3])
                        t_done = e[1]
                elif kind == "aid":
                    if fl is not None:
                        fl.add_aid(e[1], e[2])
                elif kind == "start":
                    retire()
                    fl = OnlineFixedLag(suite, hold_s=hold_s, max_behind_s=max_behind_s, on_keyframe=on_kf)
                    fl.start(e[1], e[2], e[3], e[4])
                    starts += 1
                elif kind == "end":
                    retire()
                    outq.put(("final", {**done, "starts": starts}))
                    return
            now = time.monotonic()
            if fl is not None and now - last_health >= 0.5:
                last_health = now
                h = _health(fl, max(newest - t_done, 0.0))
                for key in done:
                    h[key] += done[key]
                outq.put(("health", {**h, "starts": starts}))
    except (InputError, RuntimeError) as exc:
        outq.put(("error", str(exc).strip().splitlines()[0][:200]))
    outq.put(("final", {**done, "starts": starts}))


class SmootherProcess:
    """The fixed-lag smoother in a spawned process; ``on_keyframe(t, x, P)`` for each keyframe
    estimate (``P`` 15x15 or None), called from the pump thread."""

    def __init__(self, suite: Suite, on_keyframe, hold_s: float = 0.3, max_behind_s: float = 1.0,
                 batch_s: float = 0.02):
        ctx = mp.get_context("spawn")  # no fork of a process with threads
        self.inq = ctx.Queue()
        self.outq = ctx.Queue()
        self.proc = ctx.Process(target=_work, args=(suite.to_dict(), self.inq, self.outq, hold_s, max_behind_s),
                                name="vanav-fixed-lag", daemon=True)
        self.on_keyframe = on_keyframe
        self.batch_s = float(batch_s)
        self._events: deque = deque()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="fixed-lag-pump", daemon=True)
        self.health: dict = {"keyframes": 0, "keyframes_skipped": 0, "too_late": 0, "restarts": 0, "behind_s": 0.0,
                             "starts": 0}
        self.error = None
        self.final = None
        self.estimates = 0
        self.ready = threading.Event()

    def start(self) -> "SmootherProcess":
        from vanav.live.worker import start_shielded

        start_shielded(self.proc)
        self._thread.start()
        return self

    # -- the runtime calls these (the IMU thread: an append each) ---------------------------
    def begin(self, t: float, x0, sig0, source: str) -> None:
        self._events.append(("start", float(t), np.array(x0, dtype=float), np.array(sig0, dtype=float), source))

    def imu(self, t: float, f_b, w_b) -> None:
        self._events.append(("imu", t, f_b, w_b))

    def aid(self, t: float, aid) -> None:
        self._events.append(("aid", t, aid))

    # -- the pump ---------------------------------------------------------------------------
    def _send(self) -> None:
        n = len(self._events)
        if n:
            self.inq.put([self._events.popleft() for _ in range(n)])

    def _take(self, item) -> None:
        kind = item[0]
        if kind == "kf":
            self.estimates += 1
            self.on_keyframe(item[1], item[2], item[3])
        elif kind == "health":
            self.health.update(item[1])
        elif kind == "error":
            self.error = item[1]
        elif kind == "ready":
            self.ready.set()
        elif kind == "final":
            self.final = item[1]
            self.health.update(item[1])

    def _pump(self) -> None:
        while not self._stop.is_set():
            self._send()
            try:
                self._take(self.outq.get(timeout=self.batch_s))
                while True:
                    self._take(self.outq.get_nowait())
            except queue.Empty:
                pass

    def wait_ready(self, timeout: float = 120.0, abort=None) -> bool:
        """Wait until the process has loaded and warmed up (False: it did not within ``timeout``,
        or ``abort()`` became true -- a signal to stop)."""
        deadline = time.monotonic() + timeout
        while not self.ready.wait(0.1):
            if time.monotonic() > deadline or not self.proc.is_alive() or (abort is not None and abort()):
                return False
        return True

    def stop(self, timeout: float = 10.0) -> None:
        """Send the rest and the end, wait (up to ``timeout``) for the last estimates and the final counts."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._send()
        self.inq.put([("end",)])
        deadline = time.monotonic() + timeout
        while self.final is None and time.monotonic() < deadline:
            try:
                self._take(self.outq.get(timeout=0.1))
            except queue.Empty:
                if not self.proc.is_alive():
                    break
        self.proc.join(timeout=2.0)
        if self.proc.is_alive():
            self.proc.terminate()

    def summary(self) -> str:
        h = self.health
        s = (f"fixed-lag {h['keyframes']} keyframes ({self.estimates} published), {h['keyframes_skipped']} skipped "
             f"while behind, {h['too_late']} aids too late, {h['restarts']} smoother restarts")
        nis = h.get("nis_mean")
        if nis:
            s += ", mean NIS " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(nis.items()))
        if self.error:
            s += f" (stopped: {self.error})"
        return s
