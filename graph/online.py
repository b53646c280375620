"""The fixed-lag smoother fed as the data arrive: :class:`OnlineFixedLag`.

The same smoother as :func:`vanav.graph.run_fixed_lag` (:class:`~vanav.graph.fixed_lag.FixedLagRun`,
step for step), with its keyframe intervals built from samples and aids handed over one at a time,
as on the vehicle:

* :meth:`OnlineFixedLag.start` -- the initial state and its 1-sigma at time ``t`` (the first IMU
  sample fed must be at ``t``);
* :meth:`OnlineFixedLag.add_imu` -- a body-frame IMU sample (FRD, specific force in m/s^2 and
  angular rate in rad/s, bias-uncorrected), in time order;
* :meth:`OnlineFixedLag.add_aid` -- an aid of :mod:`vanav.models` (a DVL velocity, a tag position
  or heading, a GNSS or position fix) measured at ``t``;
* :meth:`OnlineFixedLag.estimate` -- the newest keyframe's estimate with its covariance;
  ``on_keyframe`` is called with each one as it is made, ``on_smoothed`` with each keyframe's last
  estimate as it leaves the window;
* :meth:`OnlineFixedLag.finish` -- the rest, at the end.

Inputs it cannot use are counted in ``skipped`` (non-finite or out-of-order samples, non-finite
aid times, aids after the last sample), never fed to the smoother.

Keyframes fall on the IMU samples at ``t0 + n / keyframe_hz`` (the first sample at or after each),
as offline. The interval from a keyframe to the next is added to the smoother once the IMU clock
has passed the next keyframe by ``hold_s``, so that aids arriving up to ``hold_s`` after their
measurement time (a camera pose after detection, a DVL report after transmission) still land at
their own keyframe; an aid older than that is counted (``stats.too_late``) and not used. Fed the
samples and aids of a recording in time order, the keyframe estimates are those of
``run_fixed_lag`` on it with ``[graph] tag_factor = "bundle-pose"``: the tags come as the aids it
is handed (a bundle pose's position and heading), not as corners.

When the smoother falls behind the data (``behind(t_newest)`` tells it the newest time known to
the caller, e.g. what waits in its queue), keyframes are skipped: while the samples it adds are
more than ``max_behind_s`` older than the newest, grid points make no keyframe (the interval
simply grows; ``stats.keyframes_skipped``), until it has caught up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vanav.earth import gravity
from vanav.errors import InputError
from vanav.geometry import quat_to_rot
from vanav.measurements import Events
from vanav.models import ImuModel
from vanav.runstats import FixedLagStats
from vanav.suite import InitialStateConfig, Suite

from vanav.graph.config import GraphConfig
from vanav.graph.fixed_lag import FixedLagRun
from vanav.graph.gtsam_shims import imu_params
from vanav.graph.outputs import covariance_to_error_state
from vanav.graph.problem import Interval, Measurements, _midpoints, check_imu_densities, dvl_calibration_sigma, huber_threshold

__all__ = ["KeyframeEstimate", "OnlineFixedLag"]

#: the stream of each aid, by the aid's name (``[graph] aids`` names streams)
_STREAM = {"dvl": "dvl", "dvl_beam": "dvl", "tag_position": "tags", "tag_heading": "tags", "gnss": "gnss", "position": "position"}


@dataclass(frozen=True)
class KeyframeEstimate:
    """One keyframe's estimate: ``x`` the 16-state (``p_n, v_n, b_acc, q_nb, b_gyro``), ``P`` its
    15x15 error-state covariance (``dp_n, dv_n, db_acc, dtheta, db_gyro``; the bias blocks zero:
    not computed) or None where the marginals were not computed for this keyframe."""

    k: int
    t: float
    x: np.ndarray
    P: np.ndarray | None


def _error_state_cov(x: np.ndarray, cX, cV) -> np.ndarray | None:
    if cX is None or cV is None:
        return None
    cpa = covariance_to_error_state(quat_to_rot(x[9:13]), cX)
    P = np.zeros((15, 15))
    ix = np.r_[0:3, 9:12]
    P[np.ix_(ix, ix)] = cpa
    P[3:6, 3:6] = cV
    return P


class _Constants:
    """What :class:`FixedLagRun` needs of a mission, without the mission (built from the suite)."""

    def __init__(self, suite: Suite, cfg: GraphConfig):
        check_imu_densities(suite)
        self.cfg = cfg
        self.imu = ImuModel.from_config(suite.imu)
        self.g = float(gravity(suite.site.latitude_rad))
        rw = cfg.bias_model == "random-walk"
        self.combined = rw
        self.params = imu_params(self.imu, self.g, cfg.integration_sigma, rw)
        self.gap_params = imu_params(self.imu, self.g, cfg.integration_sigma, rw, cfg.gap_accel_psd, cfg.gap_gyro_psd)
        init = suite.initial_state or InitialStateConfig()
        self.sig0 = init.sigmas()
        self.x0 = None
        self.cal_sigma = dvl_calibration_sigma(suite, cfg) if "dvl" in cfg.aids else None
        self.R_dvl = np.asarray(suite.dvl.R_dvl_to_body if suite.dvl is not None else np.eye(3), dtype=float)  # beams


class _Run(FixedLagRun):
    """The smoother's steps, their results handed to the :class:`OnlineFixedLag`, not stored."""

    def __init__(self, owner: "OnlineFixedLag", consts: _Constants, t0: float, stats: FixedLagStats, factory):
        self.owner = owner
        super().__init__(consts, factory, t0=t0, stats=stats)

    def on_online(self, k, t, x, cX, cV):
        self.owner._keyframe(k, t, x, cX, cV)

    def on_smoothed(self, k, t, x, cX, cV):
        if self.owner.on_smoothed is not None:
            self.owner.on_smoothed(KeyframeEstimate(k, t, x, _error_state_cov(x, cX, cV)))

    def on_residuals(self, iv, e2, dim):
        nis = self.owner.nis
        for name, e, d in zip(iv.meas.sensor.tolist(), e2.tolist(), dim.tolist()):
            if d:
                s = nis.setdefault(name, [0, 0.0, d])
                s[0] += 1
                s[1] += e


class OnlineFixedLag:
    """The fixed-lag smoother, fed sample by sample (see the module doc).

    ``suite``: the vehicle's suite (IMU model, site gravity, DVL calibration priors, initial
    1-sigma); ``config``: the ``[graph]`` settings (the suite's by default); ``hold_s``: how long
    after a keyframe's time its interval waits for late aids; ``max_behind_s``: how far behind the
    newest data it may fall before it skips keyframes. ``on_keyframe`` / ``on_smoothed``: called
    with a :class:`KeyframeEstimate` for each keyframe made / leaving the window.
    """

    def __init__(self, suite: Suite, config: GraphConfig | None = None, *, hold_s: float = 0.3,
                 max_behind_s: float = 1.0, on_keyframe=None, on_smoothed=None, smoother_factory=None):
        self.cfg = config or GraphConfig.from_suite(suite)
        self.consts = _Constants(suite, self.cfg)
        if not hold_s >= 0.0 or not max_behind_s > 0.0:
            raise InputError(f"fixed-lag: hold_s {hold_s!r} must be >= 0 and max_behind_s {max_behind_s!r} > 0")
        self.hold_s = float(hold_s)
        self.max_behind_s = float(max_behind_s)
        self.on_keyframe = on_keyframe
        self.on_smoothed = on_smoothed
        self._factory = smoother_factory
        self.huber = {}
        self.stats = FixedLagStats(backend="fixed-lag")
        self.nis: dict[str, list] = {}  # sensor -> [count, sum of e^2, dimension]
        # inputs not used, by reason (a non-finite sample would poison every later keyframe)
        self.skipped = {"imu_nonfinite": 0, "imu_out_of_order": 0, "aid_nonfinite": 0, "aid_after_end": 0}
        self.run: _Run | None = None
        self._newest: KeyframeEstimate | None = None
        self._t_newest_known = -math.inf
        self._n_meas = 0

    # -- feeding ------------------------------------------------------------------------------
    def start(self, t: float, x0, sig0=None, source: str = "initial_state") -> None:
        """The initial state ``x0`` (16) with 1-sigma ``sig0`` (15, the suite's ``[initial_state]``
        sigmas by default) at ``t``, the time of the first IMU sample to come."""
        x0 = np.array(x0, dtype=float)
        if x0.shape != (16,) or not np.all(np.isfinite(x0)):
            raise InputError("fixed-lag: the initial state must be 16 finite numbers")
        qn = float(np.linalg.norm(x0[9:13]))
        if abs(qn - 1.0) > 1e-3:
            raise InputError(f"fixed-lag: the initial attitude quaternion has norm {qn:g}, not 1")
        x0[9:13] /= qn
        if not math.isfinite(float(t)):
            raise InputError(f"fixed-lag: the initial state's time {t!r} is not a finite number")
        sig0 = self.consts.sig0 if sig0 is None else np.asarray(sig0, dtype=float)
        if sig0.shape != (15,) or not np.all(np.isfinite(sig0)) or not np.all(sig0 > 0):
            raise InputError("fixed-lag: the initial 1-sigma must be 15 finite numbers above 0 (error-state order)")
        self.consts.x0 = x0
        self.consts.sig0 = sig0
        self.stats.initialised_from = source
        self.t0 = float(t)
        self._grid_n = 0  # the next keyframe grid point: t0 + n / keyframe_hz
        self._kf_t = None  # the newest committed keyframe's time (the open interval's start)
        self._k = 0  # its index
        self._t: list[float] = []  # the IMU samples from the newest committed keyframe on (raw)
        self._f: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        self._kf_at: list[int] = []  # buffer indices of the keyframes not committed yet (after the newest)
        self._aids: list = []  # (t, aid) not used yet, in arrival order
        self.run = _Run(self, self.consts, self.t0, self.stats, self._factory)
        self.finished = False

    def behind(self, t_newest: float) -> None:
        """The newest time the caller knows of (its queue's newest sample): if the samples being
        added lag it by more than ``max_behind_s``, keyframes are skipped until they catch up."""
        self._t_newest_known = max(self._t_newest_known, float(t_newest))

    def add_imu(self, t: float, f_b, w_b) -> None:
        """A body-frame IMU sample at ``t`` (after the previous one)."""
        if self.run is None:
            raise RuntimeError("OnlineFixedLag.start() first")
        if self.finished:
            raise RuntimeError("OnlineFixedLag: finished (start() again for a new run)")
        t = float(t)
        f_b, w_b = np.asarray(f_b, dtype=float), np.asarray(w_b, dtype=float)
        if not (math.isfinite(t) and np.isfinite(f_b).all() and np.isfinite(w_b).all()):
            self.skipped["imu_nonfinite"] += 1  # never into the preintegration: it would poison every later keyframe
            return
        if self._t and not t > self._t[-1]:
            self.skipped["imu_out_of_order"] += 1
            return
        if not self._t:
            if abs(t - self.t0) > 1e-6:
                raise InputError(f"fixed-lag: the first IMU sample (t={t:.6f}) is not at the initial state's time "
                                 f"(t={self.t0:.6f})")
            t = self.t0
        self.stats.imu_samples += 1
        self._t.append(t)
        self._f.append(np.asarray(f_b, dtype=float))
        self._w.append(np.asarray(w_b, dtype=float))
        i = len(self._t) - 1
        step = 1.0 / self.cfg.keyframe_hz
        if i == 0 and self._kf_t is None:
            self._kf_t = t  # keyframe 0, the prior's
            self.run.start()
            self._grid_n = 1
            while self.t0 + self._grid_n * step - 1e-9 <= t:
                self._grid_n += 1
            return
        # the first sample at or after a grid point is a keyframe (several points on one sample: one)
        g = self.t0 + self._grid_n * step
        if g - 1e-9 <= t:
            skip = t < self._t_newest_known - self.max_behind_s
            while self.t0 + self._grid_n * step - 1e-9 <= t:
                self._grid_n += 1
            if skip:
                self.stats.keyframes_skipped += 1
            else:
                self._kf_at.append(i)
        self._commit(t)

    def add_aid(self, t: float, aid) -> bool:
        """An aid measured at ``t``. False: not used -- its keyframe's interval is already in the
        smoother (counted in ``stats.too_late``), it precedes the initial state, or its stream is
        not one of ``[graph] aids``."""
        if self.run is None:
            raise RuntimeError("OnlineFixedLag.start() first")
        if self.finished:
            raise RuntimeError("OnlineFixedLag: finished (start() again for a new run)")
        t = float(t)
        if not math.isfinite(t):
            self.skipped["aid_nonfinite"] += 1
            return False
        if _STREAM.get(getattr(aid, "name", None)) not in self.cfg.aids or t < self.t0 - 1e-9:
            return False
        if self._kf_t is not None and t + 1e-12 < self._kf_t and self._k > 0:
            self.stats.too_late += 1
            return False
        self._aids.append((t, aid))
        return True

    def finish(self) -> None:
        """The rest: the newest sample made a keyframe, every interval added, the window recorded."""
        if self.run is None or self._kf_t is None or self.finished:
            return
        last = len(self._t) - 1
        if last > 0 and (not self._kf_at or self._kf_at[-1] != last):
            self._kf_at.append(last)
        while self._kf_at:
            self._commit_one(final=len(self._kf_at) == 1)
        self.skipped["aid_after_end"] += len(self._aids)  # measured after the last IMU sample
        self._aids = []
        self.run.finish()
        self.finished = True
        self._update_stats()

    # -- what comes out -----------------------------------------------------------------------
    def estimate(self) -> KeyframeEstimate | None:
        """The newest keyframe's estimate (None before the first)."""
        return self._newest

    def nis_mean(self) -> dict[str, float]:
        """The mean NIS per sensor of the measurements added so far (expected: their dimension)."""
        return {name: s[1] / s[0] for name, s in self.nis.items() if s[0]}

    # -- inside ---------------------------------------------------------------------------------
    def _keyframe(self, k, t, x, cX, cV) -> None:
        est = KeyframeEstimate(k, t, x, _error_state_cov(x, cX, cV))
        self._newest = est
        self.stats.keyframes = k + 1
        if self.on_keyframe is not None:
            self.on_keyframe(est)

    def _commit(self, t_now: float) -> None:
        """Add every interval whose end the IMU clock passed by ``hold_s`` (and whose end sample
        has a successor, for its midpoint)."""
        while self._kf_at:
            j = self._kf_at[0]
            if not (t_now >= self._t[j] + self.hold_s - 1e-12 and len(self._t) > j + 1):
                break
            self._commit_one(final=False)

    def _commit_one(self, final: bool) -> None:
        j = self._kf_at.pop(0)
        t = np.asarray(self._t[:j + 1])
        # each sample held as the mean of it and the next, as offline (the mission's last sample raw)
        f = _midpoints(np.asarray(self._f[:j + 2]))[:j + 1]
        w = _midpoints(np.asarray(self._w[:j + 2]))[:j + 1]
        t0, t1 = float(t[0]), float(t[-1])
        mine, rest = [], []
        for ta, aid in self._aids:
            # anchored at the keyframe at or before it; the mission's end belongs to the last interval
            (mine if ta + 1e-12 < t1 or (final and ta <= t1 + 1e-9) else rest).append((ta, aid))
        self._aids = rest
        mine.sort(key=lambda ta: ta[0])
        meas = self._pack(mine)
        iv = Interval(self._k, t0, t1, np.ascontiguousarray(t), np.ascontiguousarray(f), np.ascontiguousarray(w),
                      meas, self._n_meas)
        self._n_meas += len(meas)
        self.run.step(iv, last=final)
        # the buffer from the new keyframe on
        del self._t[:j], self._f[:j], self._w[:j]
        self._kf_at = [i - j for i in self._kf_at]
        self._k += 1
        self._kf_t = t1
        self._update_stats()

    def _pack(self, items) -> Measurements:
        ev = Events.pack([aid for _, aid in items])
        n = len(items)
        sensor = np.array(ev.sensor, dtype=object)
        huber = np.array([huber_threshold(self.cfg, s) for s in ev.sensor])
        return Measurements(np.array([t for t, _ in items], dtype=float), np.zeros(n, dtype=np.int64), ev.typ, ev.z,
                            ev.R, ev.lever, ev.Rd, ev.flag, huber, sensor, ev.dim)

    def _update_stats(self) -> None:
        self.stats.updates = {name: s[0] for name, s in self.nis.items()}
