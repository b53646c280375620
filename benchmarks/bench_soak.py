"""Soak: the streaming filter on the vehicle for hours, memory flat and the covariance sound.

``RealtimeMekf`` is fed a 250 Hz IMU stream (the simulated exp2 mission's samples, played again
and again on a continuous clock), DVL pings and position fixes that arrive late (0-150 ms after
their time, so the filter keeps rolling back and re-running), for ``--hours`` of mission time.
Every simulated minute it records the process's resident memory and checks that the covariance
is symmetric and positive definite. Prints the memory growth after the first ten minutes (the
bound: flat within 5 MB), the worst asymmetry, the smallest eigenvalue, the speed, and the
filter's running NIS statistics (the DVL's include the seams where the mission starts again).

    python benchmarks/bench_soak.py [--hours 2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from tqdm import tqdm

import vanav
from vanav.filters import Mekf, RealtimeMekf
from vanav.models import DvlModel, ImuModel, PositionAid


def rss_mb() -> float:
    """Resident memory of this process [MB] (Linux ``/proc``)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ds = vanav.simulate("exp2", seed=args.seed)
    imu = ImuModel.from_config(ds.suite.imu)
    dvl = DvlModel.from_config(ds.suite.dvl)
    f_b, w_b = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    t_loop = np.diff(ds.imu.t)
    h_mean = float(np.mean(t_loop))
    n_loop = len(ds.imu) - 1
    valid = ds.dvl["valid"] == 1
    dvl_k = np.searchsorted(ds.imu.t, ds.dvl.t[valid])
    dvl_v = ds.dvl[["vx", "vy", "vz"]][valid]
    fix_k = np.searchsorted(ds.imu.t, np.arange(1.0, ds.imu.t[-1], 1.0))
    rng = np.random.default_rng(args.seed)
    x0 = ds.suite.initial_state.vector()
    rt = RealtimeMekf(Mekf.from_suite(ds.suite, x0))
    n_total = int(args.hours * 3600.0 / h_mean)
    t = 0.0
    late: list[tuple[float, float, object]] = []  # (arrival time, measurement time, aid)
    memory, asym, min_eig = [], 0.0, np.inf
    dvl_by_k = dict(zip(dvl_k.tolist(), dvl_v))
    fix_by_k = set(fix_k.tolist())
    wall0 = time.perf_counter()
    minute = int(60.0 / h_mean)
    for i in tqdm(range(n_total), unit="sample", mininterval=2.0, desc=f"soak {args.hours:g} h"):
        k = i % n_loop
        rt.add_imu(t, f_b[k], w_b[k])
        if k in dvl_by_k:
            late.append((t + rng.uniform(0.0, 0.15), t, dvl.aid(dvl_by_k[k])))
        if k in fix_by_k:
            # a fix near the filter's own position: the IMU played again has no consistent truth, and
            # what is measured here is memory and the covariance, not accuracy
            late.append((t + rng.uniform(0.0, 0.15), t, PositionAid(rt.mekf.p + rng.normal(0.0, 0.3, 3), 0.3**2)))
        while late and late[0][0] <= t:
            _, tm, aid = late.pop(0)
            rt.add_aid(tm, aid)
        t += t_loop[k]
        if i % minute == 0:
            P = rt.mekf.P
            asym = max(asym, float(np.max(np.abs(P - P.T))))
            min_eig = min(min_eig, float(np.linalg.eigvalsh(0.5 * (P + P.T))[0]))
            memory.append(rss_mb())
    wall = time.perf_counter() - wall0
    ten = min(10, len(memory) - 1)
    growth = max(memory[ten:]) - memory[ten]
    print(f"streamed {n_total} IMU samples ({args.hours:g} h at {1 / h_mean:.0f} Hz) in {wall:.0f} s "
          f"({args.hours * 3600 / wall:.0f}x real time, {wall / n_total * 1e6:.1f} us/sample), "
          f"{rt.rolled_back} rollbacks for late aids, {rt.dropped_late} dropped")
    print(f"resident memory: {memory[ten]:.1f} MB after 10 min, max {max(memory[ten:]):.1f} MB after -> growth "
          f"{growth:.2f} MB (bound 5 MB: {'flat' if growth <= 5.0 else 'NOT flat'})")
    print(f"covariance: worst asymmetry {asym:.1e}, smallest eigenvalue {min_eig:.1e} "
          f"({'positive definite' if min_eig > 0 else 'NOT positive definite'}) over {len(memory)} checks")
    for sensor, (mean, share, used, gated) in rt.mekf.nis.summary().items():
        print(f"NIS {sensor:9s} mean {mean:6.2f}, {100 * share:3.0f}% in the 95% band, {used} used, {gated} gated")
    print(f"NIS log: {len(rt.mekf.nis)} entries seen, {len(rt.mekf.nis.recent)} kept")


if __name__ == "__main__":
    main()
