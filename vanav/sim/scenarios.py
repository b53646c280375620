"""The paper's experiments as simulator scenarios (Section 3 of Volden et al. 2023).

Each scenario is a manoeuvre in the Trondheim harbor relative to the dockside tag bundle
at the NED origin, plus schedules of DVL bottom-lock loss and tag dropouts.
``exp2`` and ``exp2-dropout`` are the first 150 s of ``exp1-s3`` with the same seed
(the same truth and the same sensor samples), with the tag poses kept.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from vanav.earth import gravity
from vanav.errors import InputError
from vanav.sim.trajectory import HarborTrajectory, SmoothSteps, Waves
from vanav.suite import Suite, default_suite

__all__ = ["Scenario", "SCENARIOS", "get_scenario", "simulation_suite", "scenario_trajectory"]

FACING = math.radians(41.5)  # heading of a vehicle looking straight at the bundle (psi_off = 228.5 deg)


@dataclass(frozen=True)
class Scenario:
    """A named mission: manoeuvre, duration and sensor schedules."""

    name: str
    description: str
    base: str  # the manoeuvre it is cut from (itself for the three 3-minute missions)
    duration: float  # seconds kept from the base manoeuvre
    with_tags: bool
    dvl_outliers: tuple[tuple[float, float, float], ...]  # (t_start, t_end, probability) windows
    dvl_outlier_base: float  # probability of a lost bottom lock outside the windows
    tag_dropouts: tuple[tuple[float, float], ...] = ()  # windows with no tag poses at all
    # (t_start, t_end, probability) windows in which each beam alone loses lock (a dock wall, a
    # steep slope, aeration): the ping is then partial, the other beams still measure
    beam_loss: tuple[tuple[float, float, float], ...] = ()
    # the harbor's tag regions when not the paper's one bundle ([[tags.bundle]] of the suite the
    # simulator's sensors follow: simulation_suite(scenario))
    bundles: tuple = ()
    # more cameras than the suite's one ([[camera]] entries after the first, CameraConfig)
    cameras: tuple = ()


def _dock_point(along_normal: float, along_quay: float) -> tuple[float, float]:
    """NED point ``along_normal`` metres out from the quay (negative: on the water) and along it."""
    n = along_normal * math.cos(FACING) - along_quay * math.sin(FACING)
    e = along_normal * math.sin(FACING) + along_quay * math.cos(FACING)
    return n, e


def _waves(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return dict(
        sway=Waves.random(rng, 0.06, (23.0, 41.0)),
        roll_waves=Waves.random(rng, math.radians(3.0), (3.1, 4.3, 5.7)),
        pitch_waves=Waves.random(rng, math.radians(1.5), (2.7, 3.9, 6.1)),
        heave=Waves.random(rng, 0.04, (2.9, 4.1)),
    )


def _anchored(surge: SmoothSteps, heading: SmoothSteps, t_anchor: float, along_normal: float, along_quay: float,
              wave_seed: int) -> HarborTrajectory:
    """The manoeuvre placed so that at ``t_anchor`` it passes the given dock-frame point."""
    free = HarborTrajectory(surge, heading, (0.0, 0.0, 0.0), 180.0, **_waves(wave_seed))
    at = free.sample([t_anchor]).p[0]
    n, e = _dock_point(along_normal, along_quay)
    return HarborTrajectory(surge, heading, (n - at[0], e - at[1], 0.0), 180.0, **_waves(wave_seed))


def _manoeuvre_s3() -> HarborTrajectory:
    """Out of tag range for ~42 s, approach the dockside, reverse, creep, turn away, hard acceleration."""
    surge = SmoothSteps(
        0.9,
        (
            (6.0, 6.0, 0.4),  # 1.3 m/s along the quay
            (34.0, 6.0, -0.3),  # 1.0 m/s, heading for the tags
            (44.0, 10.0, -0.5),  # 0.5 m/s approaching
            (60.0, 8.0, -0.25),  # 0.25 m/s
            (68.0, 8.0, -0.25),  # stop about 4 m off the quay
            (80.0, 6.0, -0.5),  # reverse at -0.5 m/s
            (104.0, 6.0, 0.5),  # stop
            (110.0, 6.0, 0.4),  # creep forward at 0.4 m/s while turning
            (150.0, 6.0, 0.8),  # 1.2 m/s away from the quay
            (158.0, 8.0, 1.15),  # burst to 2.35 m/s
        ),
    )
    heading = SmoothSteps(
        FACING - math.radians(100.0),
        (
            (14.0, 14.0, math.radians(100.0)),  # turn towards the tags
            (84.0, 6.0, math.radians(-10.0)),  # wiggles while reversing
            (92.0, 8.0, math.radians(18.0)),
            (102.0, 6.0, math.radians(-8.0)),
            (114.0, 14.0, math.radians(-35.0)),  # tags drift to the edge of the view
            (146.0, 12.0, math.radians(-145.0)),  # turn away from the quay
        ),
    )
    return _anchored(surge, heading, 42.0, -20.0, 1.0, wave_seed=3)


def _manoeuvre_s1() -> HarborTrajectory:
    """A loop in the basin at 0.5-1.2 m/s, well away from the tags."""
    n0, e0 = _dock_point(-60.0, -10.0)
    surge = SmoothSteps(0.2, ((0.0, 8.0, 0.8), (40.0, 6.0, 0.2), (90.0, 8.0, -0.5), (120.0, 6.0, 0.6), (160.0, 8.0, -0.4)))
    heading = SmoothSteps(
        FACING + math.pi / 2,
        ((30.0, 12.0, math.radians(90.0)), (70.0, 12.0, math.radians(90.0)), (110.0, 14.0, math.radians(90.0)),
         (150.0, 10.0, math.radians(45.0))),
    )
    return HarborTrajectory(surge, heading, (n0, e0, 0.0), 180.0, **_waves(1))


def _manoeuvre_s2() -> HarborTrajectory:
    """Straight at a near-constant 1 m/s for the first 45 s, then turns and speed changes."""
    n0, e0 = _dock_point(-70.0, 40.0)
    surge = SmoothSteps(1.0, ((48.0, 6.0, -0.4), (80.0, 6.0, 0.5), (120.0, 8.0, -0.6), (150.0, 6.0, 0.4)))
    heading = SmoothSteps(
        FACING - math.pi / 2,
        ((50.0, 12.0, math.radians(-80.0)), (95.0, 14.0, math.radians(-100.0)), (135.0, 10.0, math.radians(60.0))),
    )
    return HarborTrajectory(surge, heading, (n0, e0, 0.0), 180.0, **_waves(2))


def _manoeuvre_shoal() -> HarborTrajectory:
    """Up and down a lane 25 m off the quay at 0.8 m/s, over the rock shoal there
    (``vanav.sim.sensors.SHOAL``) three times: on its flanks single DVL beams meet the rock too
    steeply and lose lock."""
    n0, e0 = _dock_point(-25.0, -80.0)
    surge = SmoothSteps(0.3, ((0.0, 6.0, 0.5),))
    heading = SmoothSteps(
        FACING + math.pi / 2,
        ((80.0, 10.0, math.radians(180.0)), (130.0, 10.0, math.radians(180.0))),
    )
    return HarborTrajectory(surge, heading, (n0, e0, 0.0), 180.0, **_waves(4))


def _station_2h() -> HarborTrajectory:
    """Two hours holding station 8 m off the dockside, facing the tags, in waves: every minute a
    short creep towards the quay and back (so that the DVL's velocity is not always zero)."""
    n0, e0 = _dock_point(-8.0, 1.0)
    steps = []
    for k in range(120):
        t = 60.0 * k + 20.0
        steps += [(t, 6.0, 0.25), (t + 10.0, 6.0, -0.5), (t + 20.0, 6.0, 0.25)]  # 0.25 m/s in, out, stop
    return HarborTrajectory(SmoothSteps(0.0, tuple(steps)), SmoothSteps(FACING), (n0, e0, 0.0), 7200.0, **_waves(4))


#: the along-quay positions [m] of the three docks of ``harbor-tour`` (tags on the quay wall)
HARBOR_DOCKS = (("dock-a", 0.0), ("dock-b", 159.7), ("dock-c", 336.5))


def _stern_camera():
    """A second camera looking aft: 1280x720 at 90 deg horizontal field of view, 15 Hz, 1 m aft
    of the vehicle centre and 0.3 m up (``T_b^cam``'s translation: the centre in its frame)."""
    from vanav.suite import CameraConfig

    return CameraConfig(name="stern", t_b_cam_m=(0.0, 0.3, -1.0), rotation_rpy_deg=(0.0, 0.0, 180.0),
                        image_size=(1280, 720), fx=640.0, fy=640.0, cx=640.0, cy=360.0, rate_hz=15.0)


def _harbor_bundles() -> tuple:
    """Three docks on the quay, each with its own small bundle (irregular layouts, IDs unique
    across the harbor): dock A three tags in a row, dock B three in an L, dock C four in a square."""
    from vanav.suite import BundleConfig

    layouts = (
        {0: (0.0, 0.0, 0.0), 1: (1.0, 0.0, 0.0), 2: (2.0, 0.0, 0.0)},
        {10: (0.0, 0.0, 0.0), 11: (1.2, 0.0, 0.0), 12: (0.0, -0.9, 0.0)},
        {20: (0.0, 0.0, 0.0), 21: (1.0, 0.0, 0.0), 22: (0.0, -1.0, 0.0), 23: (1.0, -1.0, 0.0)},
    )
    out = []
    for (name, along), layout in zip(HARBOR_DOCKS, layouts):
        n, e = _dock_point(0.0, along)
        out.append(BundleConfig(name, layout, 228.5, (n, e, 0.0)))
    return tuple(out)


def _harbor_tour() -> HarborTrajectory:
    """Ten minutes: hold 12 m off dock A, reverse, transit 160 m along the quay at 1.5 m/s, face
    and approach dock B, hold, on to dock C 177 m further, hold, back to dock B, and away from it
    bow first (its tags then behind: the stern camera's)."""
    surge = [(22.0, 4.0, -0.5), (32.0, 4.0, 0.5), (40.0, 10.0, 1.5)]  # reverse 5 m, stop, off along the quay
    heading = [(36.0, 12.0, math.radians(90.0))]
    for t_arrive, t_leave in ((146.0, 200.0), (336.0, 390.0)):
        surge += [(t_arrive, 8.0, -1.2), (t_arrive + 22.0, 6.0, -0.3),  # slow down, creep in, stop
                  (t_leave, 4.0, -0.5), (t_leave + 10.0, 4.0, 0.5), (t_leave + 18.0, 10.0, 1.5)]
        heading += [(t_arrive + 2.0, 12.0, math.radians(-90.0)), (t_leave + 14.0, 12.0, math.radians(90.0))]
    heading[-1] = (404.0, 12.0, math.radians(-90.0))  # at dock C turn back towards dock B
    surge += [(526.0, 8.0, -1.2), (548.0, 6.0, -0.3), (580.0, 6.0, 1.0)]  # at dock B, then away bow first
    heading += [(528.0, 12.0, math.radians(90.0)), (564.0, 14.0, math.radians(180.0))]  # turn the stern to the quay
    free = HarborTrajectory(SmoothSteps(0.0, tuple(surge)), SmoothSteps(FACING, tuple(heading)), (0.0, 0.0, 0.0),
                            600.0, **_waves(5))
    at = free.sample([10.0]).p[0]
    n, e = _dock_point(-12.0, 1.0)  # 12 m off dock A's middle tag at 10 s
    return dataclasses.replace(free, p0=(n - at[0], e - at[1], 0.0))


MANOEUVRES = {"exp1-s1": _manoeuvre_s1, "exp1-s2": _manoeuvre_s2, "exp1-s3": _manoeuvre_s3, "station-2h": _station_2h,
              "exp1-shoal": _manoeuvre_shoal, "harbor-tour": _harbor_tour}

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("exp1-s1", "Experiment 1, scenario 1: 3 min in the basin, few DVL outliers (DVL + gyro open loop, no tags)",
                 "exp1-s1", 180.0, False, (), 0.01),
        Scenario("exp1-s2", "Experiment 1, scenario 2: many DVL outliers in the first 40 s at near-constant velocity",
                 "exp1-s2", 180.0, False, ((0.0, 40.0, 0.6),), 0.01),
        Scenario("exp1-s3", "Experiment 1, scenario 3: many DVL outliers at the end while accelerating hard (surge > 2 m/s)",
                 "exp1-s3", 180.0, False, ((150.0, 180.0, 0.6),), 0.01),
        Scenario("exp2", "Experiment 2: first 150 s of scenario 3; 42 s out of tag range, then tag-aided approach and reverse",
                 "exp1-s3", 150.0, True, ((150.0, 180.0, 0.6),), 0.01),
        Scenario("exp2-dropout", "Experiment 2 with a tag dropout from 110 s to the end",
                 "exp1-s3", 150.0, True, ((150.0, 180.0, 0.6),), 0.01, ((110.0, 150.0),)),
        Scenario("exp1-partial-lock", "Experiment 1, scenario 1 with frequent partial bottom lock: from 20 to 170 s each "
                 "beam alone loses lock 15 % of the time (DVL + gyro, no tags)", "exp1-s1", 180.0, False, (), 0.01,
                 beam_loss=((20.0, 170.0, 0.15),)),
        Scenario("exp1-shoal", "Experiment 1 over a rock shoal: up and down a lane 25 m off the quay, whose steep "
                 "flanks lose single DVL beams (DVL + gyro, no tags)", "exp1-shoal", 180.0, False, (), 0.01),
        Scenario("harbor-tour", "A whole harbor: 10 min along a quay with three docks 160-177 m apart, one tag bundle "
                 "each, and a stern camera; DVL dead reckoning between them, tag-aided at each dock", "harbor-tour",
                 600.0, True, (), 0.01, bundles=_harbor_bundles(), cameras=(_stern_camera(),)),
        Scenario("station-2h", "2 h holding station 8 m off the tags in waves, a short creep every minute "
                 "(long live replays, memory)", "station-2h", 7200.0, True, (), 0.01),
    )
}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise InputError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None


def simulation_suite(scenario: str | None = None) -> Suite:
    """The suite the simulator's sensors follow: the paper's, with the IMU mounted at yaw = pi,
    and the scenario's tag regions as ``[[tags.bundle]]`` and its more cameras as ``[[camera]]``
    entries when it has its own."""
    base = default_suite()
    suite = base.replace(imu=dataclasses.replace(base.imu, rotation_rpy_deg=(0.0, 0.0, 180.0)))
    sc = get_scenario(scenario) if scenario is not None else None
    if sc is not None and sc.bundles:
        suite = suite.replace(tags=dataclasses.replace(suite.tags, bundle=sc.bundles))
    if sc is not None and sc.cameras:
        suite = suite.replace(extra_cameras=sc.cameras)
    return suite


def scenario_trajectory(scenario: str, suite: Suite | None = None) -> HarborTrajectory:
    """The truth manoeuvre of a scenario (the full base manoeuvre: 180 s, two hours for ``station-2h``)."""
    sc = get_scenario(scenario)
    suite = suite or simulation_suite(scenario)
    traj = MANOEUVRES[sc.base]()
    return dataclasses.replace(traj, g=float(gravity(suite.site.latitude_rad)))
