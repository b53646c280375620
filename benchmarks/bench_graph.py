"""Benchmark: the factor-graph backends against the MEKF on one 3-minute mission.

A 180 s, 250 Hz mission with DVL and tag poses (exp1-s3 with its tag poses kept), one core.
Prints medians of several runs (wall time, times real time, and the ratio to the MEKF's replay
measured in the same process):

* the MEKF replay (``vanav.run(ds, "mekf")``) -- the baseline;
* the full-batch smoother (``run_batch``, initialised from that MEKF run; its parts);
* the fixed-lag smoother (``run_fixed_lag``, 5 s lag, 10 Hz keyframes), with the DVL
  calibration estimated (default) and without it;
* with ``--breakdown``: where the fixed-lag smoother's time goes -- its GTSAM calls (iSAM2
  updates, estimates, marginals) timed through a wrapper around the smoother, per keyframe,
  the rest being Python around them, the problem set-up and the outputs (best of the runs).

    python benchmarks/bench_graph.py [--repeat 3] [--breakdown]
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time
import warnings

import vanav
from vanav.filters import run_mekf
from vanav.graph import GraphConfig, run_batch, run_fixed_lag


def _median(fn, repeat):
    times, out = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


class _TimedSmoother:
    """An ``IncrementalFixedLagSmoother`` whose calls (and its iSAM2's marginals) are timed."""

    TIMED = {"update": "update", "calculateEstimate": "estimate", "calculateEstimatePose3": "estimate",
             "calculateEstimateVector": "estimate", "calculateEstimateConstantBias": "estimate",
             "marginalCovariance": "marginals"}

    def __init__(self, smoother, clock):
        self._s, self._clock = smoother, clock

    def _timed(self, fn, label):
        def call(*args):
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                self._clock[label] += time.perf_counter() - t0
        return call

    def getISAM2(self):
        isam, outer = self._s.getISAM2(), self

        class _Isam:
            def __getattr__(self, name):
                fn = getattr(isam, name)
                return outer._timed(fn, "marginals") if "arginal" in name else fn
        return _Isam()

    def __getattr__(self, name):
        fn = getattr(self._s, name)
        label = self.TIMED.get(name)
        return self._timed(fn, label) if label else fn


def _breakdown(ds, config, repeat):
    from vanav.graph.fixed_lag import default_smoother

    best = None
    for _ in range(max(1, repeat)):
        clock = collections.defaultdict(float)
        t0 = time.perf_counter()
        tr = run_fixed_lag(ds, config, smoother_factory=lambda lag: _TimedSmoother(default_smoother(config, lag), clock))
        total = time.perf_counter() - t0
        if best is None or total < best[0]:
            best = (total, dict(clock), tr.stats.keyframes)
    total, clock, K = best
    g = sum(clock.values())
    parts = ", ".join(f"{k} {v:.3f} s" for k, v in sorted(clock.items(), key=lambda kv: -kv[1]))
    return (f"{total:.3f} s; GTSAM calls {g:.3f} s = {1e3 * g / K:.3f} ms per keyframe ({parts}); "
            f"the rest {total - g:.3f} s = {1e3 * (total - g) / K:.3f} ms per keyframe; "
            f"150x real time leaves {1e3 * ds.duration / 150 / K:.3f} ms per keyframe")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--breakdown", action="store_true", help="time the fixed-lag smoother's GTSAM calls")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    ds = vanav.simulate("exp1-s3", seed=0, with_tags=True)
    T = ds.duration
    print(f"mission: {T:.0f} s, {len(ds.imu)} IMU samples, {len(ds.dvl)} DVL, {len(ds.tag_pose)} tag poses")
    warm = ds.between(40.0, 50.0)  # compile / load the numba caches first
    run_batch(warm, init=run_mekf(warm)), run_fixed_lag(warm)

    t_mekf, m = _median(lambda: run_mekf(ds), args.repeat)
    t_batch, b = _median(lambda: run_batch(ds, init=m), args.repeat)
    t_fl, fl = _median(lambda: run_fixed_lag(ds), args.repeat)
    t_fl_off, fl_off = _median(lambda: run_fixed_lag(ds, GraphConfig(dvl_calibration="off")), args.repeat)

    def row(name, t, tr):
        r = vanav.evaluate(tr, ds.truth).metrics
        print(f"{name:38s} {t:7.3f} s  {T / t:7.0f}x real time  {t / t_mekf:6.1f}x the MEKF   "
              f"RMSE e_p {r['pos_rmse_m']:.3f} m, NEES {r['nees_mean']:.2f}")

    print(f"{'backend':38s} {'median':>9s}")
    row("MEKF replay (baseline)", t_mekf, m)
    row("batch smoother (from the MEKF run)", t_batch, b)
    row("batch smoother incl. its MEKF init", t_batch + t_mekf, b)
    row("fixed-lag smoother", t_fl, fl)
    row("fixed-lag smoother, DVL calibration off", t_fl_off, fl_off)
    parts = ", ".join(f"{k} {v:.3f} s" for k, v in b.stats.timings_s.items())
    print(f"batch parts (last run): {parts}; {b.stats.iterations} iterations, {b.stats.keyframes} keyframes")
    if args.breakdown:
        print("fixed-lag breakdown (best of the runs):", _breakdown(ds, GraphConfig(), args.repeat))
        print("  DVL calibration off:", _breakdown(ds, GraphConfig(dvl_calibration="off"), args.repeat))
    print(f"targets: batch <= 1 s ({'met' if t_batch <= 1.0 else 'NOT met'}); "
          f"fixed-lag >= 150x real time ({'met' if T / t_fl >= 150 else 'NOT met'})")


if __name__ == "__main__":
    main()
