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
from vanav.models import Aid, GravityAid

__all__ = ["RealtimeMekf", "warm_up"]

#: the order aids of one instant are stacked in (as the replay stacks them)
PRIORITY = {"tag_position": 0, "tag_heading": 1, "gnss": 2, "position": 3, "gravity": 4, "dvl": 5}
#: an aid at ``t`` belongs to the first IMU sample at or after ``t - PLACE_TOL_S`` (as the replay places it)
PLACE_TOL_S = 1e-9


@dataclass
class _Slot:
    t: float
    f: np.ndarray
    w: np.ndarray
    aids: list = field(default_factory=list)
    before: tuple | None = None  # filter snapshot before this sample was stepped
    after: tuple | None = None  # (posterior x, posterior P) of this sample once stepped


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
    newest, whose interval is not known yet); :meth:`current` gives the estimate at the newest
    sample at once. Aids of one instant are stacked in the replay's order; with
    ``stack_gravity`` the gravity reference is stacked with every absolute aid as the replay does
    (``[mekf] gravity_aid``), so that the same inputs give the replay's estimate to rounding.
    ``on_final(t, x, P)`` is called for each sample once no late aid can change it any more (it
    left the late window), in time order; :meth:`flush` finalises the rest.
    """

    def __init__(self, mekf: Mekf, late_window_s: float | None = None, stack_gravity: bool = False, on_final=None):
        self.mekf = mekf
        self.late_window_s = mekf.config.late_window_s if late_window_s is None else float(late_window_s)
        self._done: deque[_Slot] = deque()  # stepped samples inside the window
        self._pending: _Slot | None = None  # the newest sample, waiting for its interval
        self._early: list[tuple[float, Aid]] = []  # aids newer than the newest IMU sample
        self.dropped_late = 0
        self.rolled_back = 0
        cfg = mekf.config
        self._gravity = None
        if stack_gravity and cfg.gravity_aid != "never":
            self._gravity = (cfg.gravity_aid == "always", cfg.gravity_sigma ** 2)
        self.on_final = on_final

    def _place(self, slot: "_Slot", aid: Aid) -> None:
        slot.aids.append(aid)
        if self._gravity is not None and (aid.absolute or self._gravity[0]) \
                and not any(a.name == "gravity" for a in slot.aids):
            slot.aids.append(GravityAid(self._gravity[1]))

    def _step(self, slot: "_Slot", t_next: float, fresh: bool = False) -> None:
        if slot.aids:
            slot.aids.sort(key=lambda a: PRIORITY.get(a.name, 9))  # stable: time order within a sensor
        if fresh or slot.before is None:  # (settle() took it already, off the time-critical path)
            slot.before = _snapshot(self.mekf)
        self.mekf.t = slot.t
        self.mekf.step(slot.f, slot.w, t_next - slot.t, slot.aids)
        # the posterior kept: at once in a rollback, else by settle() (nothing changes it before)
        slot.after = (self.mekf.posterior_x.copy(), self.mekf.posterior_P.copy()) if fresh else None
        self._done.append(slot)

    def _finalise(self, slot: "_Slot") -> None:
        if self.on_final is not None and slot.after is not None:
            self.on_final(slot.t, *slot.after)

    def flush(self) -> None:
        """Finalise every stepped sample still inside the late window (at the end of a run)."""
        while self._done:
            self._finalise(self._done.popleft())

    def current(self, copy: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
        """``(t, x, P)``: the estimate at the newest IMU sample, with the aids already known for
        it (the prediction from the sample before, updated by a copy of the filter if it has any).
        ``copy=False``: ``x`` and ``P`` may be the filter's own arrays, valid until the next call
        that changes it (for a caller that only reads them at once)."""
        slot = self._pending
        if slot is None:
            return self.mekf.t, self.mekf.x.copy(), self.mekf.P.copy()
        if not slot.aids:
            if not copy:
                return slot.t, self.mekf.x, self.mekf.P
            return slot.t, self.mekf.x.copy(), self.mekf.P.copy()
        snap = _snapshot(self.mekf)
        aids = sorted(slot.aids, key=lambda a: PRIORITY.get(a.name, 9))
        self.mekf.t = slot.t
        self.mekf.step(slot.f, slot.w, 1e-6, aids)
        out = (slot.t, self.mekf.posterior_x.copy(), self.mekf.posterior_P.copy())
        _restore(self.mekf, snap)
        return out

    def add_imu(self, t: float, f_b, w_b) -> None:
        """A new IMU sample at time ``t``; steps the previous one."""
        if self.advance(t, f_b, w_b):
            self.settle()

    def advance(self, t: float, f_b, w_b) -> bool:
        """The time-critical half of :meth:`add_imu`: the previous sample stepped to ``t``, so that
        :meth:`current` gives sample ``t``'s estimate; :meth:`settle` must follow (before the next
        sample or aid) with the bookkeeping. False: ``t`` is not after the previous sample (counted)."""
        t = float(t)
        if self._pending is not None:
            if not t > self._pending.t:
                self.mekf.counts["imu_bad_interval"] += 1
                return False
            self._step(self._pending, t)
        self._pending = _Slot(t, np.asarray(f_b, dtype=float), np.asarray(w_b, dtype=float))
        keep = []
        for ta, aid in self._early:
            if ta <= t:
                self._place(self._pending, aid)
            else:
                keep.append((ta, aid))
        self._early = keep
        return True

    def settle(self) -> None:
        """The rest of :meth:`add_imu`: samples that left the late window finalised, the filter's
        state kept for a rollback to the newest sample."""
        t = self._pending.t
        done = self._done
        if done and done[-1].after is None:
            done[-1].after = (self.mekf.posterior_x.copy(), self.mekf.posterior_P.copy())
        while self._done and self._done[0].t < t - self.late_window_s:
            self._finalise(self._done.popleft())
        self._pending.before = _snapshot(self.mekf)

    def add_aid(self, t: float, aid: Aid) -> bool:
        """An aid measured at time ``t``. Returns False if it came too late and was dropped."""
        return self.add_aids([(t, aid)])[0]

    def add_aids(self, items) -> list[bool]:
        """Aids ``(t, aid)`` that arrived together (a tag pose's position and heading): each placed
        at its sample, the filter rolled back once, to the earliest stepped sample that got one.
        One bool per aid: False for one too late, dropped."""
        out = []
        first = None  # the earliest stepped sample that got an aid
        times = None
        for t, aid in items:
            t = float(t) - PLACE_TOL_S
            if self._pending is None or t > self._pending.t:
                self._early.append((t, aid))
                out.append(True)
                continue
            if times is None:
                times = [s.t for s in self._done]
            j = bisect.bisect_left(times, t)  # first stepped sample at or after t
            if j == len(times):
                prev = times[-1] if times else -np.inf
                if t > prev:
                    self._place(self._pending, aid)
                    out.append(True)
                    continue
                self.dropped_late += 1
                out.append(False)
                continue
            if j == 0 and (not times or t <= times[0] - self._interval_guess()):
                self.dropped_late += 1
                out.append(False)
                continue
            self._place(self._done[j], aid)
            first = j if first is None else min(first, j)
            out.append(True)
        if first is not None:  # roll back to that sample and re-run the window with the aids in place
            slots = list(self._done)[first:]
            _restore(self.mekf, slots[0].before)
            for _ in range(len(slots)):
                self._done.pop()
            nxt = [s.t for s in slots[1:]] + [self._pending.t]
            for slot, t_next in zip(slots, nxt):
                self._step(slot, t_next, fresh=True)
            self._pending.before = None  # the filter moved: taken again when the sample is stepped
            self.rolled_back += 1
        return out

    def _interval_guess(self) -> float:
        if len(self._done) >= 2:
            return self._done[-1].t - self._done[-2].t
        return 0.0


def warm_up(suite, config=None) -> None:
    """A few samples of a resting vehicle, a DVL ping (when the suite has a DVL) and a position
    through a :class:`RealtimeMekf`: the streaming filter's kernels compiled or loaded now, not at
    the first sample (``vanav live`` does this before its sources connect; ``vanav compile``)."""
    from vanav.models import DvlModel, PositionAid

    x0 = np.zeros(16)
    x0[9] = 1.0
    rt = RealtimeMekf(Mekf.from_suite(suite, x0, config=config), stack_gravity=True)
    f = np.array([0.0, 0.0, -9.81])
    dvl = DvlModel.from_config(suite.dvl) if suite.dvl is not None else None
    for k in range(6):
        rt.add_imu(0.004 * k, f, np.zeros(3))
        if k == 2 and dvl is not None:
            rt.add_aid(0.009, dvl.aid(np.zeros(3)))
        if k == 4:
            rt.add_aid(0.017, PositionAid(np.zeros(3), 1.0))
    rt.current()
