"""The harbor simulator: the paper's missions with known truth.

``simulate("exp2", seed=0)`` returns a :class:`~vanav.dataset.Dataset` with IMU, DVL,
tag-bundle poses (experiment 2 only), GNSS, the RTK INS reference and the exact truth.
The same seed gives the same samples; ``exp2`` is the first 150 s of ``exp1-s3``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vanav.dataset import Dataset
from vanav.streams import Table
from vanav.earth import gravity
from vanav.sim.scenarios import MANOEUVRES, SCENARIOS, Scenario, get_scenario, simulation_suite
from vanav.sim.scenarios import scenario_trajectory as trajectory
from vanav.sim.sensors import (
    SensorSettings,
    initial_state_section,
    lose_beams,
    simulate_dvl,
    simulate_gnss,
    simulate_imu,
    simulate_rtk,
    simulate_tags,
    truth_table,
)
from vanav.sim.trajectory import HarborTrajectory
from vanav.suite import DatasetInfo, Suite, default_suite

__all__ = ["simulate", "simulation_suite", "trajectory", "plan", "SCENARIOS", "Scenario", "SensorSettings", "list_scenarios"]

T0_NS = 1_632_135_600_000_000_000  # 2021-09-20 11:00 UTC, a plausible clock for the recording


def plan(scenario: str, dt: float = 0.1):
    """The scenario's manoeuvre as its autopilot commands it (surge and heading, without the
    waves), a :class:`~vanav.integrity.Plan` on the mission's clock: what
    ``Trajectory.predict_integrity(..., plan=...)`` predicts the trust time along."""
    return trajectory(scenario).plan(dt)


def list_scenarios() -> list[tuple[str, str]]:
    return [(s.name, s.description) for s in SCENARIOS.values()]


def simulate(scenario: str = "exp2", seed: int = 0, suite: Suite | None = None,
             settings: SensorSettings | None = None, with_tags: bool | None = None) -> Dataset:
    """Simulate a mission. The base manoeuvre's sensors are drawn in full, then cut to the
    scenario's duration, so scenarios sharing a base share their samples for a seed.
    ``with_tags`` overrides whether the tag-pose stream is kept (experiment 1 drops it)."""
    sc = get_scenario(scenario)
    base = get_scenario(sc.base)
    suite = suite or simulation_suite(scenario)
    st = settings or SensorSettings()
    traj = trajectory(scenario, suite)
    rng_imu, rng_dvl, rng_cam, rng_rtk, rng_gnss, rng_init = np.random.default_rng(seed).spawn(6)
    T = base.duration
    imu, truth, b_acc, b_gyr = simulate_imu(traj, suite, T, rng_imu, st)
    clean: list = []
    dvl = simulate_dvl(traj, suite, base, T, rng_dvl, st, clean)  # the base schedule: shared samples
    if sc.beam_loss or clean[1].any():  # its own generator: the other streams stay those of the base
        dvl = lose_beams(dvl, clean[0], sc.beam_loss, np.random.default_rng([seed, 0xBEA]), st, clean[1])
    more = [np.random.default_rng([seed, 0xCA, c]) for c in range(1, len(suite.cameras))]  # the other cameras'
    keep_tags = sc.with_tags if with_tags is None else with_tags
    # the camera draws from generators of its own: leaving it out when its stream is dropped
    # changes nothing else
    corner_rngs = [np.random.default_rng([seed, 0xC0, c]) for c in range(len(suite.cameras))]  # the corners' own
    dets: list = []
    tags = simulate_tags(traj, suite, sc, T, rng_cam, st, more, corner_rngs, dets) if keep_tags else None
    rtk = simulate_rtk(traj, T, rng_rtk, st)
    gnss = simulate_gnss(traj, suite, T, rng_gnss, st)
    every = max(1, int(round(suite.imu.rate_hz / st.rtk_rate_hz)))
    info = DatasetInfo(name=sc.name, t0_ns=T0_NS, seed=int(seed), scenario=sc.name, description=sc.description)
    init = initial_state_section(truth, rng_init, st) if suite.initial_state is None else suite.initial_state
    ds = Dataset(
        suite=suite.replace(dataset=info, initial_state=init),
        imu=imu,
        dvl=dvl,
        tag_pose=tags,
        tag_detections=dets[0] if dets else None,
        gnss=gnss,
        truth=truth_table(truth, b_acc, b_gyr, every),
        rtk=rtk,
        source=f"simulated:{sc.name}:seed={seed}",
    )
    ds = ds.between(0.0, sc.duration) if sc.duration < T else ds
    return _on_the_nanosecond_clock(ds)


def _on_the_nanosecond_clock(ds: Dataset) -> Dataset:
    """Round every time to whole nanoseconds, as bag stamps are, so that a mission written to a
    bag and read back has exactly the same times as its dataset directory."""
    changes = {}
    for name, tab in ds.streams().items():
        data = tab.data.copy()
        data[:, 0] = np.round(data[:, 0] * 1e9) / 1e9
        changes[name] = Table(tab.columns, data)
    return dataclasses.replace(ds, **changes)
