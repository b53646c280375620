"""The fixed-lag smoother: GTSAM's ``IncrementalFixedLagSmoother`` (iSAM2) over a sliding window.

One update per keyframe, in time order, with what a vehicle would have at that moment: the IMU
factor (and bias factor) from the previous keyframe, and every measurement taken since that
keyframe as one factor on it (:mod:`vanav.graph._kernels`), linearised at the smoother's current
estimate and handed over as a :class:`gtsam.LinearContainerFactor` (so no Python runs inside the
optimiser). A measurement factor is relinearised (removed and added again) when its keyframe's
estimate has moved beyond ``relinearize_rad`` / ``relinearize_m_s`` from the linearisation point;
the IMU factors are relinearised by iSAM2 itself.

Outputs: the *online* trajectory -- the newest keyframe's estimate after each update, propagated
by the IMU to the following samples, what the vehicle would use -- and the *smoothed* one, each
keyframe's estimate as it leaves the window (``Trajectory.variants["smoothed"]``). Marginal
covariances of both for NEES.

Failures are survived: an update that throws (an indeterminate system after a long dropout, a
marginalised key requested) restarts the smoother at the predicted state with the last good
marginal covariances (inflated), and is counted in ``stats.smoother_restarts``; measurements
whose keyframe has already left the window are counted as ``too_late`` and skipped.
"""

from __future__ import annotations

import math
import time
import warnings

import gtsam
import numpy as np
from tqdm import tqdm
from gtsam.symbol_shorthand import B, V, X

from vanav.dataset import Dataset
from vanav.errors import DataWarning
from vanav.geometry import quat_to_rot
from vanav.runstats import DvlCalibration, FixedLagStats
from vanav.trajectory import Trajectory

from vanav.graph.config import GraphConfig
from vanav.graph.gtsam_shims import (C, insert_bias, insert_keyframe, insert_state, insert_vector, state_vector, to_bias,
                                     to_pose)
from vanav.graph.outputs import keyframe_trajectory, nis_by_sensor
from vanav.graph.problem import (Problem, on_cal, bias_step, build_problem, linearize_interval, motion_factors,
                                 preintegrate, priors)

__all__ = ["run_fixed_lag", "FixedLagRun"]

_INFLATE = 4.0  # variance inflation of the restart priors


def _lin_values(k: int, x: np.ndarray, cal) -> gtsam.Values:
    v = gtsam.Values()
    insert_state(v, k, x)
    if cal is not None:
        insert_vector(v, C, cal)
    return v


def default_smoother(cfg: GraphConfig, lag: float) -> gtsam.IncrementalFixedLagSmoother:
    """The smoother a run uses unless given a factory: iSAM2 with ``cfg.factorization``."""
    p = gtsam.ISAM2Params()
    p.relinearizeSkip = 10
    p.setRelinearizeThreshold(0.1)
    p.findUnusedFactorSlots = True  # the marginalised factors' slots are reused: the factor list stays window-sized
    # QR by default: with the DVL calibration key, Cholesky reports indeterminate systems that
    # are not (the Gauss-Markov bias steps carry 1e13 of information) and the smoother restarts
    p.setFactorization("QR" if cfg.factorization == "qr" else "CHOLESKY")
    return gtsam.IncrementalFixedLagSmoother(lag, p)


class FixedLagRun:
    """The fixed-lag smoother stepped one keyframe interval at a time (see the module doc).

    ``prob`` provides the mission's constants (``cfg``, preintegration parameters, ``g``, the IMU
    model, ``x0``/``sig0``, ``cal_sigma``, ``new_stats``) and, offline, its intervals
    (:meth:`Problem.interval`). :meth:`run` steps every interval of a :class:`Problem` and keeps
    each keyframe's online and smoothed estimates in arrays; :class:`vanav.graph.OnlineFixedLag`
    drives the same steps with intervals built as the samples arrive. Only the keyframes in the
    window are held (``_kf``, ``_iv``); each result leaves through :meth:`on_online`,
    :meth:`on_smoothed` and :meth:`on_residuals`, which this class stores and a subclass may
    override (an online run publishes them and keeps nothing).
    """

    def __init__(self, prob, smoother_factory=None, t0: float | None = None, stats=None):
        self.prob = prob
        self.factory = smoother_factory or self._default_smoother
        self.lag = self._smoother_lag()
        self.smoother = self.factory(self.lag)
        self.t0 = float(prob.kf_t[0]) if t0 is None else float(t0)
        self.cal = None if prob.cal_sigma is None else np.zeros(prob.cal_sigma.size)
        self.cal_cov = None
        self.stats = stats if stats is not None else prob.new_stats(FixedLagStats, "fixed-lag")
        self.stats.lag_s = prob.cfg.lag_s
        self.lin_at: dict[int, tuple[list[int], np.ndarray]] = {}  # anchor -> (factor slots, lin state)
        self._unit: dict[int, object] = {}
        # the window: keyframe -> [t, online state, cov_X, cov_V, covariance due]; interval -> Interval
        self._kf: dict[int, list] = {}
        self._iv: dict = {}
        self.next_smooth = 0  # the first keyframe whose smoothed value is not recorded yet
        self._prev_cov = (None, None)  # the newest keyframe's online marginals (None: not computed)
        cfg = prob.cfg
        self._next_check = self.t0 + cfg.relinearize_every_s
        self._next_cov = self.t0 + cfg.covariance_every_s
        self._grid_n = 0  # the next point of the smoothed covariances' grid (t0 + n covariance_every_s)
        self._cur = None
        self._objs = None  # cur's Pose3, velocity and bias when they came from the smoother
        if isinstance(prob, Problem):  # offline: every keyframe's results in arrays
            K = prob.K
            self.xk = np.full((K, 16), np.nan)
            self.cov_X = np.full((K, 6, 6), np.nan)
            self.cov_V = np.full((K, 3, 3), np.nan)
            self.xs = np.full((K, 16), np.nan)  # smoothed: the last estimate before leaving the window
            self.cov_Xs = np.full((K, 6, 6), np.nan)
            self.cov_Vs = np.full((K, 3, 3), np.nan)
            self.e2 = np.full(len(prob.meas), np.nan)
            self.dim = np.zeros(len(prob.meas), dtype=np.int64)

    def _default_smoother(self, lag: float):
        return default_smoother(self.prob.cfg, lag)

    # -- what leaves (stored here; an online run overrides) -----------------------------------
    def on_online(self, k: int, t: float, x: np.ndarray, cX, cV) -> None:
        """Keyframe ``k``'s estimate right after the update that made it (marginals or None)."""
        self.xk[k] = x
        if cX is not None:
            self.cov_X[k], self.cov_V[k] = cX, cV

    def on_smoothed(self, k: int, t: float, x: np.ndarray, cX, cV) -> None:
        """Keyframe ``k``'s last estimate before it leaves the window (marginals or None)."""
        self.xs[k] = x
        if cX is not None:
            self.cov_Xs[k], self.cov_Vs[k] = cX, cV

    def on_residuals(self, iv, e2: np.ndarray, dim: np.ndarray) -> None:
        """The squared whitened residuals of an interval's measurements (at their latest linearisation)."""
        self.e2[iv.first:iv.first + e2.size] = e2
        self.dim[iv.first:iv.first + e2.size] = dim

    # -- helpers -------------------------------------------------------------------------------
    def _block(self) -> float:
        return min(self.prob.cfg.marginalize_every_s, self.prob.cfg.lag_s)

    def _smoother_lag(self) -> float:
        """The lag handed to the smoother. It marginalises keys stamped before ``newest - lag``;
        stamps are multiples of the block (or keyframe times), so a lag that is a multiple of
        them would make a block's fate hang on a rounding error in that comparison (it did: the
        smoothed values of some blocks were recorded a block early). The lag used keeps
        ``ceil(lag_s / block)`` whole blocks behind the newest one, half a block to spare."""
        cfg = self.prob.cfg
        blk = self._block()
        if blk <= 0:
            return cfg.lag_s + 0.5 / cfg.keyframe_hz
        return (math.ceil(cfg.lag_s / blk - 1e-9) + 0.5) * blk

    def _stamp(self, t: float) -> float:
        """The smoother's timestamp of a key made at ``t``: floored to a block of
        ``marginalize_every_s`` (at most ``lag_s``), so that old keys leave the window a block at a
        time (the window spans ``lag_s`` to ``lag_s + marginalize_every_s``)."""
        blk = self._block()
        t0 = self.t0
        return t0 + math.floor((t - t0) / blk + 1e-9) * blk if blk > 0 else t

    def _cov_due(self, t: float) -> bool:
        """Whether the keyframe at ``t`` (the next after the last asked) is the first at or after a
        point of the grid ``t0 + n covariance_every_s``: its smoothed marginals are computed."""
        step = self.prob.cfg.covariance_every_s
        due = False
        while self.t0 + self._grid_n * step - 1e-9 <= t:
            due = True
            self._grid_n += 1
        return due

    def _estimate(self, k: int, est: gtsam.Values | None = None) -> np.ndarray:
        # for reading many keys: one copy of the window's estimate instead of three binding calls a key
        est = self.smoother.calculateEstimate() if est is None else est
        if not est.exists(X(k)):
            raise RuntimeError(f"keyframe {k} is not in the window")
        return state_vector(est.atPose3(X(k)), est.atVector(V(k)), est.atConstantBias(B(k)))

    def newest(self, k: int):
        """Keyframe ``k``'s estimate (and the DVL calibration's) key by key, where
        ``calculateEstimate()`` would copy the whole window: ``(state 16-vector, (Pose3, velocity,
        bias))``."""
        sm = self.smoother
        objs = (sm.calculateEstimatePose3(X(k)), sm.calculateEstimateVector(V(k)), sm.calculateEstimateConstantBias(B(k)))
        if self.cal is not None:
            self.cal = sm.calculateEstimateVector(C)
        return state_vector(*objs), objs

    def marginals(self, k: int):
        """Marginal covariances of ``X(k)`` and ``V(k)``, one key at a time (iSAM2 caches the
        Bayes-tree shortcuts this needs, so keys near each other share the cost; its joint
        marginal does not), the joint one when that fails."""
        isam = self.smoother.getISAM2()
        try:
            return isam.marginalCovariance(X(k)), isam.marginalCovariance(V(k))
        except (RuntimeError, IndexError):  # IndexError: the key is not in the Bayes tree
            pass
        try:
            J = isam.jointMarginalCovariance(gtsam.KeyVector([X(k), V(k)])).fullMatrix()
            return J[0:6, 0:6], J[6:9, 6:9]
        except (RuntimeError, IndexError):
            self.stats.marginal_failures += 1
            return None, None

    def _meas_factors(self, iv, xk_row: np.ndarray, lp: gtsam.Values | None = None):
        """Linearised factors of the measurements of interval ``iv`` (anchored at its keyframe, at
        state ``xk_row``; ``lp``: a Values holding it, and the calibration, for the containers): the
        rows of :func:`vanav.graph.batch.measurement_factors` (``split``), built here without its
        vectorised bookkeeping, which costs more than it saves on the one to three measurements of
        a keyframe."""
        if not len(iv.meas):
            return []
        k = iv.k
        A, b, e2, wt, dim = linearize_interval(self.prob, iv, xk_row, cal=self.cal)
        self.on_residuals(iv, e2, dim)
        if lp is None:
            lp = _lin_values(k, xk_row, self.cal)
        dims = dim.tolist()
        dvl = on_cal(self.prob, iv.meas).tolist()
        parts = ((False, B(k), slice(9, 15)), (True, C, slice(15, 15 + self.cal.size))) if self.cal is not None else \
            ((None, B(k), slice(9, 15)),)
        out = []
        for want, third, cols in parts:
            sel = [i for i, d in enumerate(dims) if d and (want is None or dvl[i] == want)]
            if not sel:
                continue
            if len(sel) == 1:
                a, r = A[sel[0], :dims[sel[0]]], b[sel[0], :dims[sel[0]]]
            else:
                a = np.concatenate([A[i, :dims[i]] for i in sel])
                r = np.concatenate([b[i, :dims[i]] for i in sel])
            n = r.shape[0]
            unit = self._unit.get(n)
            if unit is None:
                unit = self._unit[n] = gtsam.noiseModel.Unit.Create(n)
            out.append(gtsam.LinearContainerFactor(
                gtsam.JacobianFactor(X(k), a[:, 0:6], V(k), a[:, 6:9], third, a[:, cols], r, unit), lp))
        return out

    def start(self, x0: np.ndarray | None = None, sig0: np.ndarray | None = None) -> None:
        """The priors on keyframe 0 (at ``t0``; the problem's initial state by default)."""
        prob = self.prob
        x0 = prob.x0 if x0 is None else np.asarray(x0, dtype=float)
        sig0 = prob.sig0 if sig0 is None else np.asarray(sig0, dtype=float)
        g = priors(x0, sig0)
        vals = _lin_values(0, x0, self.cal)
        t0 = self._stamp(self.t0)
        ts = {X(0): t0, V(0): t0, B(0): t0}
        if self.cal is not None:
            g.add(gtsam.PriorFactorVector(C, np.zeros(prob.cal_sigma.size), gtsam.noiseModel.Diagonal.Sigmas(prob.cal_sigma)))
            ts[C] = t0
        self.smoother.update(g, vals, ts)
        cX, cV = self.marginals(0)
        self._kf[0] = [self.t0, x0.copy(), cX, cV, self._cov_due(self.t0)]
        self._prev_cov = (cX, cV)
        self._cur = x0.copy()
        self.on_online(0, self.t0, x0.copy(), cX, cV)

    def _restart(self, k1: int, t1: float, x_pred: np.ndarray, reason: str):
        """A fresh smoother at keyframe ``k1`` (at ``t1``) with priors from the last good marginals."""
        self.stats.smoother_restarts += 1
        self.stats.restart_reasons.append(f"t={t1:.2f}: {reason}")
        self._record_smoothed(range(self.next_smooth, k1))  # what the old window still knows
        self.next_smooth = max(self.next_smooth, k1)
        self.smoother = self.factory(self.lag)
        self.lin_at.clear()
        cX, cV = self._prev_cov
        cX = cX if cX is not None and np.all(np.isfinite(cX)) else np.diag(np.r_[np.radians([1, 1, 5]), 1, 1, 1] ** 2)
        cV = cV if cV is not None and np.all(np.isfinite(cV)) else np.eye(3)
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(X(k1), to_pose(x_pred), gtsam.noiseModel.Gaussian.Covariance(_INFLATE * cX)))
        g.add(gtsam.PriorFactorVector(V(k1), np.asarray(x_pred[3:6], float),
                                      gtsam.noiseModel.Gaussian.Covariance(_INFLATE * cV + 1e-6 * np.eye(3))))
        sb = np.concatenate([self.prob.sig0[6:9], self.prob.sig0[12:15]])
        g.add(gtsam.PriorFactorConstantBias(B(k1), to_bias(x_pred), gtsam.noiseModel.Diagonal.Sigmas(sb)))
        t = self._stamp(t1)
        ts = {X(k1): t, V(k1): t, B(k1): t}
        if self.cal is not None:
            cc = self.cal_cov if self.cal_cov is not None else np.diag(self.prob.cal_sigma**2)
            g.add(gtsam.PriorFactorVector(C, self.cal, gtsam.noiseModel.Gaussian.Covariance(_INFLATE * cc)))
            ts[C] = t
        self.smoother.update(g, _lin_values(k1, x_pred, self.cal), ts)

    def _relinearize_window(self, k_now: int):
        """Replace measurement factors whose keyframe moved away from their linearisation point."""
        cfg = self.prob.cfg
        t_old = self._kf[k_now][0] - cfg.lag_s + 2.0 / cfg.keyframe_hz
        redo_remove, redo_add, redo_k = [], gtsam.NonlinearFactorGraph(), []
        est = self.smoother.calculateEstimate()  # one copy of the window instead of a call per key
        # the window's attitudes and velocities at once (Values keeps its keys sorted)
        keys = np.asarray(est.keys(), dtype=np.uint64)
        in_win = (keys[(keys >> np.uint64(56)) == ord("x")] & np.uint64((1 << 56) - 1)).astype(np.int64)
        R_now = gtsam.utilities.extractPose3(est)[:, 0:9].reshape(-1, 3, 3)
        v_now = gtsam.utilities.extractVectors(est, "v")
        ks = np.fromiter(self.lin_at.keys(), dtype=np.int64, count=len(self.lin_at))
        t_ks = np.array([self._kf[k][0] if k in self._kf else -math.inf for k in ks.tolist()])
        if in_win.size:
            row = np.searchsorted(in_win, ks).clip(0, in_win.size - 1)
            keep = (in_win[row] == ks) & (t_ks >= t_old)
        else:
            row, keep = np.zeros(ks.size, dtype=np.int64), np.zeros(ks.size, dtype=bool)
        for k in ks[~keep].tolist():  # leaving or left the window
            del self.lin_at[k]
        ks, row = ks[keep], row[keep]
        if ks.size:
            x_lin = np.stack([self.lin_at[k][1] for k in ks.tolist()])
            # the angle between the two attitudes: cos = (trace(R_lin' R_now) - 1) / 2
            cos = 0.5 * (np.einsum("kij,kij->k", quat_to_rot(x_lin[:, 9:13]), R_now[row]) - 1.0)
            moved = (np.arccos(np.clip(cos, -1.0, 1.0)) > cfg.relinearize_rad) | \
                (np.linalg.norm(v_now[row] - x_lin[:, 3:6], axis=1) > cfg.relinearize_m_s)
            for k in ks[moved].tolist():
                x = self._estimate(k, est)
                redo_remove.extend(self.lin_at[k][0])
                fs = self._meas_factors(self._iv[k], x)
                for f in fs:
                    redo_add.add(f)
                redo_k.append((k, x, len(fs)))
        if redo_remove:
            self.smoother.update(redo_add, gtsam.Values(), {}, redo_remove)
            new_slots = list(self.smoother.getISAM2Result().getNewFactorsIndices())
            pos = 0
            for k, x, n in redo_k:
                self.lin_at[k] = (new_slots[pos:pos + n], x)
                pos += n
            self.stats.relinearized += len(redo_k)

    # -- one step -------------------------------------------------------------------------------
    def step(self, iv, last: bool = False) -> np.ndarray:
        """Add interval ``iv`` (keyframe ``k = iv.k``, the newest, to ``k+1``): its IMU and
        measurement factors, one smoother update; returns keyframe ``k+1``'s online estimate
        (``last``: the mission's last keyframe, whose marginals are always computed)."""
        prob, cfg = self.prob, self.prob.cfg
        k = iv.k
        k1 = k + 1
        cur, objs = self._cur, self._objs
        self._iv[k] = iv
        pose, vel, bias = objs if objs is not None else (to_pose(cur), np.asarray(cur[3:6], float), to_bias(cur))
        # one linearisation point for this step's containers: X, V, B of k (and the
        # calibration) for the measurements, B(k), B(k+1) for the bias factor
        lp = gtsam.Values()
        insert_keyframe(lp, k, pose, vel, bias)
        insert_bias(lp, B(k1), bias)
        if self.cal is not None:
            insert_vector(lp, C, self.cal)
        pim = preintegrate(prob, iv.t, iv.f[:-1], iv.w[:-1], bias)
        motion, pim = motion_factors(prob, k, pim, bias, bias, None if prob.combined else bias_step(prob.imu, iv.t1 - iv.t0),
                                     lin_point=lp)
        ns = pim.predict(gtsam.NavState(pose, vel), bias)
        new = gtsam.NonlinearFactorGraph()
        for f in motion:
            new.add(f)
        meas = self._meas_factors(iv, cur, lp)
        for f in meas:
            new.add(f)
        vals = gtsam.Values()
        p1, v1 = ns.pose(), ns.velocity()
        insert_keyframe(vals, k1, p1, v1, bias)
        t1 = iv.t1
        ts1 = self._stamp(t1)
        ts = {X(k1): ts1, V(k1): ts1, B(k1): ts1}
        if self.cal is not None:
            ts[C] = ts1  # the calibration never leaves the window
        self._record_leaving(ts1, k)
        try:
            self.smoother.update(new, vals, ts)
            if meas:
                slots = list(self.smoother.getISAM2Result().getNewFactorsIndices())[len(motion):]
                self.lin_at[k] = (slots, cur.copy())
        except RuntimeError as exc:
            self._restart(k1, t1, state_vector(p1, v1, bias), str(exc).strip().splitlines()[0][:120])
            self.stats.too_late += len(iv.meas)
        try:
            cur, objs = self.newest(k1)
        except (RuntimeError, IndexError) as exc:
            cur, objs = state_vector(p1, v1, bias), None
            self._restart(k1, t1, cur, str(exc).strip().splitlines()[0][:120])
        cX = cV = None
        if t1 >= self._next_cov or last:
            self._next_cov = t1 + cfg.covariance_every_s
            cX, cV = self.marginals(k1)
        self._prev_cov = (cX, cV)
        self._kf[k1] = [t1, cur, cX, cV, self._cov_due(t1)]
        self.on_online(k1, t1, cur, cX, cV)
        if cfg.relinearize_every_s > 0 and t1 >= self._next_check:
            self._next_check = t1 + cfg.relinearize_every_s
            try:
                self._relinearize_window(k1)
            except RuntimeError as exc:
                self._restart(k1, t1, cur, "relinearisation: " + str(exc).strip().splitlines()[0][:100])
                objs = None
        self._cur, self._objs = cur, objs
        return cur

    def finish(self) -> None:
        """Record what is left in the window (the end of a run), and the DVL calibration's marginal."""
        k_last = max(self._kf) if self._kf else -1
        if k_last >= 0:
            self._kf[k_last][4] = True
        self._record_smoothed(range(self.next_smooth, k_last + 1))
        self.next_smooth = k_last + 1
        if self.cal is not None:
            try:
                self.cal_cov = self.smoother.marginalCovariance(C)
            except RuntimeError:
                self.cal_cov = None

    # -- the run ------------------------------------------------------------------------------
    def run(self, progress: bool = False):
        """Every interval of the :class:`Problem`, in order."""
        prob = self.prob
        K = prob.K
        self.start()
        rng = range(K - 1)
        if progress:
            rng = tqdm(rng, desc="fixed-lag", unit="kf", leave=False)
        for k in rng:
            self.step(prob.interval(k), last=k == K - 2)
        self.finish()
        return self

    def _record_leaving(self, ts_new: float, k_last: int):
        """Record the smoothed value of the keyframes that the coming update (whose newest keys are
        stamped ``ts_new``) will marginalise: their last estimate in the window."""
        cut = ts_new - self.lag  # the smoother's own test (keys stamped before it leave)
        j1 = self.next_smooth
        while j1 <= k_last and self._stamp(self._kf[j1][0]) < cut:
            j1 += 1
        if j1 > self.next_smooth:
            self._record_smoothed(range(self.next_smooth, j1))
            self.next_smooth = j1

    def _record_smoothed(self, keys):
        """The smoothed value (estimate and, where due, marginals) of keyframes ``keys``, all at
        once: a block of keys near each other shares the Bayes tree's cached shortcuts, so after
        the first marginal the others cost little. They leave the window's bookkeeping."""
        keys = list(keys)
        if not keys:
            return
        try:
            est = self.smoother.calculateEstimate()
        except RuntimeError:
            est = gtsam.Values()
        for j in keys:
            t, x_on, cX_on, cV_on, due = self._kf.pop(j)
            self._iv.pop(j, None)
            try:
                x = self._estimate(j, est)
            except (RuntimeError, IndexError):  # lost in a restart: keep the online value
                self.on_smoothed(j, t, x_on, cX_on, cV_on)
                continue
            cX = cV = None
            if due:
                cX, cV = self.marginals(j)
            self.on_smoothed(j, t, x, cX, cV)


def _fill(t: np.ndarray, cov: np.ndarray, causal: bool = False) -> np.ndarray:
    """Covariances at the keyframes without one: interpolated linearly in time between those with
    one, or (``causal``, for the online estimate) the last one computed, held."""
    flat = cov.reshape(len(cov), -1)
    have = np.all(np.isfinite(flat), axis=1)
    if have.all() or not have.any():
        return cov
    if causal:
        idx = np.maximum.accumulate(np.where(have, np.arange(len(cov)), 0))
        return cov[idx]
    out = np.column_stack([np.interp(t, t[have], flat[have, i]) for i in range(flat.shape[1])])
    return out.reshape(cov.shape)


def run_fixed_lag(ds: Dataset, config: GraphConfig | None = None, progress: bool = False,
                  smoother_factory=None) -> Trajectory:
    """Run the fixed-lag smoother over a mission: the online trajectory (IMU rate by default),
    with the smoothed one in ``variants["smoothed"]``."""
    wall0 = time.perf_counter()
    prob = build_problem(ds, config)
    run = FixedLagRun(prob, smoother_factory).run(progress)
    stats = run.stats
    if stats.smoother_restarts:
        warnings.warn(f"{ds.name}: the fixed-lag smoother restarted {stats.smoother_restarts} time(s) "
                      f"({stats.restart_reasons[0]})", DataWarning, stacklevel=2)
    if run.cal is not None:
        if prob.dvl_cal:
            stats.dvl_calibration = DvlCalibration.from_estimate(
                run.cal[0:6], None if run.cal_cov is None else run.cal_cov[0:6, 0:6])
        stats.clock_offsets = prob.clock_offsets(run.cal, run.cal_cov)
        stats.camera_extrinsics = prob.camera_extrinsics(run.cal, run.cal_cov)
        stats.dvl_lever_arm = prob.dvl_lever_arm(run.cal, run.cal_cov)
    seen = run.dim > 0
    nis = nis_by_sensor(prob, np.where(seen, run.e2, 0.0), run.dim)
    stats.updates = {name: int(v.t.size) for name, v in nis.items()}
    t = prob.kf_t
    online = keyframe_trajectory(prob, run.xk, _fill(t, run.cov_X, True), _fill(t, run.cov_V, True), "fixed-lag", False,
                                 stats, nis)
    smoothed = keyframe_trajectory(prob, run.xs, _fill(t, run.cov_Xs), _fill(t, run.cov_Vs), "fixed-lag-smoothed", True,
                                   stats, nis)
    online.variants["smoothed"] = smoothed
    stats.run_time_s = time.perf_counter() - wall0
    return online
