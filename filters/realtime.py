"""Real-time use: asynchronous sensors feeding the MEKF, with late measurements handled.

On the vehicle, IMU samples and aids arrive as they come. :class:`RealtimeMekf` steps the
:class:`~vanav.filters.mekf.Mekf` once the interval to the next IMU sample is known, applies
each aid at the IMU sample that closes its interval (as the replay does), and when an aid
arrives after its time has been processed -- but within ``late_window_s`` -- rolls the filter
back to that sample and re-runs the buffered IMU samples, so a late aid lands at its own time.
Older aids are dropped and counted.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from vanav.filters.mekf import Mekf
from vanav.models import Aid

__all__ = ["RealtimeMekf"]


@dataclass
class _Slot:
    t: float
    f: np.ndarray
    w: np.ndarray
    aids: list = field(default_factory=list)
    before: tuple | None = None  # filter snapshot before this sample was stepped


def _snapshot(m: Mekf) -> tuple:
    return (m.x.copy(), m.P.copy(), m.vhold.copy(), m.st.copy(), m.t, m.posterior_x.copy(), m.posterior_P.copy(),
            m.nis.state(), dict(m.rejected), dict(m.counts))


def _restore(m: Mekf, s: tuple) -> None:
    m.x[:], m.P[:], m.vhold[:], m.st[:] = s[0], s[1], s[2], s[3]
    m.t = s[4]
    m.posterior_x[:], m.posterior_P[:] = s[5], s[6]
    m.nis.restore(s[7])
    m.rejected, m.counts = dict(s[8]), dict(s[9])


class RealtimeMekf:
    """Feed a :class:`Mekf` with :meth:`add_imu` (body-frame samples) and :meth:`add_aid`.

    The filter's estimate is that of the last IMU sample processed (one sample behind the
    newest, whose interval is not known yet).
    """

    def __init__(self, mekf: Mekf, late_window_s: float | None = None):
        self.mekf = mekf
        self.late_window_s = mekf.config.late_window_s if late_window_s is None else float(late_window_s)
        self._done: deque[_Slot] = deque()  # stepped samples inside the window
        self._pending: _Slot | None = None  # the newest sample, waiting for its interval
        self._early: list[tuple[float, Aid]] = []  # aids newer than the newest IMU sample
        self.dropped_late = 0
        self.rolled_back = 0

    def add_imu(self, t: float, f_b, w_b) -> None:
        """A new IMU sample at time ``t``; steps the previous one."""
        t = float(t)
        if self._pending is not None:
            if not t > self._pending.t:
                self.mekf.counts["imu_bad_interval"] += 1
                return
            slot = self._pending
            slot.before = _snapshot(self.mekf)
            self.mekf.t = slot.t
            self.mekf.step(slot.f, slot.w, t - slot.t, slot.aids)
            self._done.append(slot)
            while self._done and self._done[0].t < t - self.late_window_s:
                self._done.popleft()
        self._pending = _Slot(t, np.asarray(f_b, dtype=float), np.asarray(w_b, dtype=float))
        keep = []
        for ta, aid in self._early:
            if ta <= t:
                self._pending.aids.append(aid)
            else:
                keep.append((ta, aid))
        self._early = keep

    def add_aid(self, t: float, aid: Aid) -> bool:
        """An aid measured at time ``t``. Returns False if it came too late and was dropped."""
        t = float(t)
        if self._pending is None or t > self._pending.t:
            self._early.append((t, aid))
            return True
        times = [s.t for s in self._done]
        j = bisect.bisect_left(times, t)  # first stepped sample at or after t
        if j == len(times):
            prev = times[-1] if times else -np.inf
            if t > prev:
                self._pending.aids.append(aid)
                return True
            self.dropped_late += 1
            return False
        if j == 0 and (not times or t <= times[0] - self._interval_guess()):
            self.dropped_late += 1
            return False
        # roll back to sample j and re-run the window with the aid in place
        slots = list(self._done)[j:]
        _restore(self.mekf, slots[0].before)
        slots[0].aids.append(aid)
        for _ in range(len(slots)):
            self._done.pop()
        nxt = [s.t for s in slots[1:]] + [self._pending.t]
        for slot, t_next in zip(slots, nxt):
            slot.before = _snapshot(self.mekf)
            self.mekf.t = slot.t
            self.mekf.step(slot.f, slot.w, t_next - slot.t, slot.aids)
            self._done.append(slot)
        self.rolled_back += 1
        return True

    def _interval_guess(self) -> float:
        if len(self._done) >= 2:
            return self._done[-1].t - self._done[-2].t
        return 0.0
