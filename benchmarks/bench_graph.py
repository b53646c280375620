"""Benchmark: the factor-graph backends against the MEKF on one 3-minute mission.

A 180 s, 250 Hz mission with DVL and tag poses (exp1-s3 with its tag poses kept), one core.
Prints medians of several runs (wall time, times real time, and the ratio to the MEKF's replay
measured in the same process):

* the MEKF replay (``vanav.run(ds, "mekf")``) -- the baseline;
* the full-batch smoother (``run_batch``, initialised from that MEKF run; its parts);
* the fixed-lag smoother (``run_fixed_lag``, 5 s lag, 10 Hz keyframes), with the DVL
  calibration estimated (default) and without it.

    python benchmarks/bench_graph.py [--repeat 3]
"""

from __future__ import annotations

import argparse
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    ds = vanav.simulate("exp1-s3", seed=0, with_tags=True)
    T = ds.duration
    print(f"mission: {T:.0f} s, {len(ds.imu)} IMU samples, {len(ds.dvl)} DVL, {len(ds.tag_pose)} tag poses")
    warm = ds.between(40.0, 50.0)  # compile / load the numba caches first
    run_mekf(warm), run_batch(warm), run_fixed_lag(warm)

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
    parts = ", ".join(f"{k} {v:.3f} s" for k, v in b.stats["timings_s"].items())
    print(f"batch parts (last run): {parts}; {b.stats['iterations']} iterations, {b.stats['keyframes']} keyframes")
    print(f"targets: batch <= 1 s ({'met' if t_batch <= 1.0 else 'NOT met'}); "
          f"fixed-lag >= 150x real time ({'met' if T / t_fl >= 150 else 'NOT met'})")


if __name__ == "__main__":
    main()
