"""Benchmark: MEKF replay speed per IMU sample, against GTSAM's NavStateImuEKF.

A 180 s, 250 Hz mission with DVL and tag updates (exp1-s3 with its tag poses kept). Prints
medians of several runs:
* the compiled replay loop alone (microseconds per IMU sample, times real time);
* the whole vanav.run (aid construction, Algorithm 1, packing, replay, output);
* the streaming Mekf.step from Python, per sample;
* GTSAM's NavStateImuEKF (9-state C++ filter, no biases) predicted over the same IMU samples
  from Python -- the baseline, and the ratio against it;
* memory: the replay's extra allocation per IMU sample (tracemalloc), apart from the outputs.

    python benchmarks/bench_mekf.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import tracemalloc

import gtsam
import numpy as np

import vanav
from _timing import median_time
from vanav.earth import gravity
from vanav.filters import Mekf, MekfConfig, initial_state, run_mekf, schedule_aids
from vanav.filters import _core as core
from vanav.filters.mekf import initial_covariance
from vanav.measurements import Events
from vanav.models import ImuModel, TagBundleModel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    ds = vanav.simulate("exp1-s3", seed=0, with_tags=True)
    n = len(ds.imu)
    print(f"mission: {ds.duration:.0f} s, {n} IMU samples, {len(ds.dvl)} DVL, {len(ds.tag_pose)} tag poses")
    cfg = MekfConfig()
    run_mekf(ds, cfg)  # compile / load the cache

    imu = ImuModel.from_config(ds.suite.imu)
    f_b, w_b = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    f_b, w_b = np.ascontiguousarray(f_b), np.ascontiguousarray(w_b)
    k0, x0, _ = initial_state(ds, TagBundleModel.from_config(ds.suite.tags, ds.suite.camera), f_b)
    items, _ = schedule_aids(ds, cfg, ds.imu.t, k0)
    ev = Events(len(items))
    ev_k = np.array([k for k, _ in items], dtype=np.int64)
    for i, (_, aid) in enumerate(items):
        ev.put(i, aid, 0.0)
    g = float(gravity(ds.suite.site.latitude_rad))
    Q = imu.Q_continuous()
    cfgv = MekfConfig.mark_diagonal(cfg.cfg_array(imu.t_acc_s, imu.t_gyro_s, g, True), Q)
    P0 = initial_covariance(ds.suite.initial_state)
    t = np.ascontiguousarray(ds.imu.t)

    def replay():
        out_x, out_sig = np.empty((n, 16)), np.empty((n, 9))
        out_mode, out_ppa, out_hb = np.empty(n, dtype=np.int64), np.empty((n, 21)), np.empty((n, 8))
        core.replay_core(t, f_b, w_b, x0.copy(), P0.copy(), P0, np.zeros(3), np.zeros(core.N_ST), Q, cfgv, ev_k,
                         *ev.args(), ev.nis, ev.status, out_x, out_sig, out_mode, out_ppa, out_hb, cfg.max_imu_dt_s,
                         cfg.gap_noise(Q, True))

    t_core = median_time(replay, args.repeat)
    t_run = median_time(lambda: vanav.run(ds), args.repeat)

    by_k = {}
    for k, aid in items:
        by_k.setdefault(k, []).append(aid)
    m_steps = min(n, 20000)

    def stream(steps=m_steps):
        m = Mekf.from_suite(ds.suite, x0, config=cfg)
        for k in range(steps - 1):
            m.step(f_b[k], w_b[k], t[k + 1] - t[k], by_k.get(k, ()))

    stream(min(n, 2000))  # the streaming kernels are their own compiled functions: load or compile them first

    t_stream = median_time(stream, max(1, args.repeat // 2)) / (m_steps - 1) * n

    params = gtsam.PreintegrationParams.MakeSharedD(g)
    params.setAccelerometerCovariance(np.eye(3) * imu.accel_noise_density**2)
    params.setGyroscopeCovariance(np.eye(3) * imu.gyro_noise_density**2)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    nav0 = gtsam.NavState(gtsam.Rot3.Quaternion(*x0[9:13]), x0[0:3], x0[3:6])

    def gtsam_ekf():
        ekf = gtsam.NavStateImuEKF(nav0, np.eye(9) * 1e-2, params)
        for k in range(n - 1):
            ekf.predict(w_b[k], f_b[k], t[k + 1] - t[k])

    t_gtsam = median_time(gtsam_ekf, args.repeat)

    tracemalloc.start()
    replay()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    outputs = n * (16 + 9 + 1 + 21) * 8
    us = 1e6 / n
    print(f"vanav MEKF, compiled replay loop:   {t_core * us:6.2f} us/sample  ({ds.duration / t_core:7.0f}x real time)")
    print(f"vanav.run(ds, 'mekf'), end to end:  {t_run * us:6.2f} us/sample  ({ds.duration / t_run:7.0f}x real time)")
    print(f"Mekf.step from Python (streaming):  {t_stream * us:6.2f} us/sample  ({ds.duration / t_stream:7.0f}x real time)")
    print(f"GTSAM NavStateImuEKF from Python:   {t_gtsam * us:6.2f} us/sample  (baseline, 9 states, no biases)")
    print(f"ratio GTSAM / vanav replay loop:    {t_gtsam / t_core:6.2f}x")
    print(f"ratio GTSAM / vanav streaming step: {t_gtsam / t_stream:6.2f}x")
    print(f"replay peak memory beyond the outputs: {(peak - outputs) / 1e3:.0f} kB for {n} samples "
          f"({max(peak - outputs, 0) / n:.1f} B/sample)")


if __name__ == "__main__":
    main()
