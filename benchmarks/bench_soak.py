"""Soak: the streaming filter on the vehicle for hours, memory flat and the covariance sound.

``RealtimeMekf`` is fed a 250 Hz IMU stream of a vehicle holding station (specific force and
rate with the suite's white noise and a constant bias), DVL pings at 8 Hz and position fixes at
1 Hz that arrive late (0-150 ms after their time, so the filter keeps rolling back and re-running),
for ``--hours`` of mission time. Every simulated minute it records the process's resident memory
and checks that the covariance is symmetric and positive definite. Prints the memory growth after
the first ten minutes (the bound: flat within 5 MB), the worst asymmetry, the smallest eigenvalue,
the speed, and the filter's running NIS statistics (about the measurement's dimension when honest).

    python benchmarks/bench_soak.py [--hours 2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from tqdm import tqdm

import vanav
from vanav.earth import gravity
from vanav.filters import Mekf, RealtimeMekf
from vanav.models import DvlModel, ImuModel, PositionAid
from vanav.suite import InitialStateConfig


def rss_mb() -> float:
    """Resident memory of this process [MB] (Linux ``/proc``)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    suite = vanav.default_suite()
    suite = suite.replace(initial_state=InitialStateConfig(p_n_m=(0.0, 0.0, 0.0), v_n_m_s=(0.0, 0.0, 0.0),
                                                           rpy_deg=(0.0, 0.0, 0.0)))
    imu, dvl = ImuModel.from_config(suite.imu), DvlModel.from_config(suite.dvl)
    rate, h = suite.imu.rate_hz, 1.0 / suite.imu.rate_hz
    rng = np.random.default_rng(args.seed)
    g = float(gravity(suite.site.latitude_rad))
    block = int(rate * 60)  # one simulated minute of samples at a time
    sd_f, sd_w = imu.accel_noise_density * np.sqrt(rate), imu.gyro_noise_density * np.sqrt(rate)
    bias_f, bias_w = rng.normal(0.0, 0.005, 3), rng.normal(0.0, 2e-5, 3)
    rt = RealtimeMekf(Mekf.from_suite(suite, suite.initial_state.vector()))
    n_min = int(round(args.hours * 60))
    late: list[tuple[float, float, object]] = []  # (arrival time, measurement time, aid)
    memory, asym, min_eig = [], 0.0, np.inf
    every_dvl, every_fix = int(rate / 8), int(rate)
    wall0 = time.perf_counter()
    k = 0
    for _ in tqdm(range(n_min), unit="min", desc=f"soak {args.hours:g} h"):
        f_b = np.array([0.0, 0.0, -g]) + bias_f + rng.normal(0.0, sd_f, (block, 3))
        w_b = bias_w + rng.normal(0.0, sd_w, (block, 3))
        for i in range(block):
            t = k * h
            rt.add_imu(t, f_b[i], w_b[i])
            if k % every_dvl == 0:
                late.append((t + rng.uniform(0.0, 0.15), t, dvl.aid(rng.normal(0.0, suite.dvl.sigma_m_s, 3))))
            if k % every_fix == 0:
                late.append((t + rng.uniform(0.0, 0.15), t, PositionAid(rng.normal(0.0, 0.3, 3), 0.3**2)))
            while late and late[0][0] <= t:
                _, tm, aid = late.pop(0)
                rt.add_aid(tm, aid)
            k += 1
        P = rt.mekf.P
        asym = max(asym, float(np.max(np.abs(P - P.T))))
        min_eig = min(min_eig, float(np.linalg.eigvalsh(0.5 * (P + P.T))[0]))
        memory.append(rss_mb())
    wall = time.perf_counter() - wall0
    ten = min(10, len(memory) - 1)
    growth = max(memory[ten:]) - memory[ten]
    print(f"streamed {k} IMU samples ({args.hours:g} h at {rate:.0f} Hz) in {wall:.0f} s "
          f"({args.hours * 3600 / wall:.0f}x real time, {wall / k * 1e6:.1f} us/sample), "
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
