"""Beam-level DVL: a ping on which some of the A50's four beams lost bottom lock aids with each
beam that kept it, in both backends, from one shared model; the all-beam rule of the paper
(``[dvl] partial_lock = "drop"``) is the reference it is measured against."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import vanav
from vanav.filters import Mekf, MekfConfig
from vanav.geometry import euler_to_quat
from vanav.models import BeamAid, DvlAid
from vanav.models.dvl import A50_BEAMS, BEAM_VARIANCE_FACTOR
from vanav.models.state import ImuSample, NavState

pytestmark = pytest.mark.filterwarnings("ignore::vanav.DataWarning")


def _state(rng):
    x = np.zeros(16)
    x[0:3], x[3:6] = rng.normal(size=3), rng.normal(size=3)
    x[9:13] = euler_to_quat(*rng.normal(size=3) * 0.5)
    x[13:16] = rng.normal(size=3) * 1e-3
    return x


def test_a_beam_is_the_dvl_prediction_along_it():
    """With a lever arm and a rotated DVL: each beam's prediction and Jacobian are the DVL aid's
    projected on the beam's direction, and the Jacobian is the prediction's finite difference."""
    rng = np.random.default_rng(1)
    Rd = vanav.geometry.quat_to_rot(euler_to_quat(0.02, -0.03, 0.7))
    lever = np.array([0.4, -0.1, 0.3])
    for _ in range(5):
        x = NavState.from_vector(_state(rng))
        imu = ImuSample(rng.normal(size=3), rng.normal(size=3) * 0.3)
        dvl = DvlAid(np.zeros(3), 1e-4, lever, Rd)
        for k in range(4):
            beam = BeamAid(0.0, 1e-4, A50_BEAMS[k], lever, Rd)
            assert beam.predict(x, imu)[0] == pytest.approx(A50_BEAMS[k] @ dvl.predict(x, imu), abs=1e-14)
            np.testing.assert_allclose(beam.jacobian(x, imu)[0], A50_BEAMS[k] @ dvl.jacobian(x, imu), atol=1e-14)
        # the Jacobian against central differences of the prediction over the error state
        H = BeamAid(0.0, 1e-4, A50_BEAMS[2], lever, Rd).jacobian(x, imu)[0]
        for i in range(15):
            dx = np.zeros(15)
            dx[i] = 1e-6
            up, dn = x.retract(dx), x.retract(-dx)
            num = (BeamAid(0.0, 1e-4, A50_BEAMS[2], lever, Rd).predict(up, imu)[0]
                   - BeamAid(0.0, 1e-4, A50_BEAMS[2], lever, Rd).predict(dn, imu)[0]) / 2e-6
            assert num == pytest.approx(H[i], abs=1e-7), i


def test_three_beams_hold_the_information_of_their_solution():
    """The MEKF updated with three beams of one ping is the MEKF updated with the 3-D velocity
    solved from them, its covariance (B' W B)^-1: the same information, exactly (to rounding)."""
    rng = np.random.default_rng(2)
    x0 = _state(rng)
    A = rng.normal(size=(15, 15))
    P0 = A @ A.T * 1e-3 + np.eye(15) * 1e-4
    cfg = MekfConfig(dead_reckoning="off", bias_decay=False)
    Q = np.eye(12) * 1e-8
    z = rng.normal(size=3) * 0.3
    var = np.array([1e-4, 2e-4, 4e-4])
    keep = [0, 1, 3]
    B = A50_BEAMS[keep]
    beams = [BeamAid(B[i] @ z, var[i], B[i]) for i in range(3)]
    W = np.diag(1.0 / var)
    C = np.linalg.inv(B.T @ W @ B)
    v = C @ B.T @ W @ (B @ z)
    one = Mekf(x0, P0, Qd=Q, config=cfg)
    one.step([0.0, 0.0, -9.81], [0.0, 0.0, 0.0], 0.004, beams)
    three = Mekf(x0, P0, Qd=Q, config=cfg)
    three.step([0.0, 0.0, -9.81], [0.0, 0.0, 0.0], 0.004, [DvlAid(v, C)])
    np.testing.assert_allclose(one.x, three.x, rtol=0, atol=1e-11)
    np.testing.assert_allclose(one.P, three.P, rtol=0, atol=1e-12 * np.abs(P0).max())


def _drop(ds):
    return dataclasses.replace(ds, suite=ds.suite.replace(dvl=dataclasses.replace(ds.suite.dvl, partial_lock="drop")))


@pytest.mark.slow
def test_partial_lock_pings_refresh_the_hold_and_lower_the_drift():
    """exp1-partial-lock (single beams lose lock in bursts: 39 % of the pings partial), the MEKF's
    default dead reckoning, seeds 0-2: pings of three beams refresh the held velocity that the
    all-beam rule lets go stale, so the drift falls. The hold makes its lag good at each ping,
    which leaves the all-beam rule's longer gaps little to lose: the RMSE does not fall with the
    beams (their solution is noisier), it stays within a fifth."""
    rows = []
    for seed in (0, 1, 2):
        ds = vanav.simulate("exp1-partial-lock", seed=seed)
        beams, drop = vanav.run(ds), vanav.run(_drop(ds))
        cb, cd = beams.stats.streams["dvl"], drop.stats.streams["dvl"]
        assert cb.beam_pings > 400 and cb.rejected["no_bottom_lock"] + cb.beam_pings == cd.rejected["no_bottom_lock"]
        mb, md = (vanav.evaluate(t, ds.truth).metrics for t in (beams, drop))
        rows.append((mb["pos_rmse_m"], md["pos_rmse_m"], mb["drift_pct"], md["drift_pct"]))
    r = np.mean(rows, axis=0)
    assert r[2] < 0.95 * r[3] and r[0] < 1.2 * r[1], r


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["mekf", "fixed-lag"])
def test_fused_beams_have_the_nis_of_their_noise_and_keep_the_estimate_consistent(backend):
    """Fused one by one (the MEKF with the DVL always in the error state; the fixed-lag smoother's
    factors, with the estimated DVL calibration applied to the beams as to the 3-D velocity):
    each beam's mean NIS per dof is the DVL's own (the suite's sigma_m_s is conservative by the
    same factor for both), and the estimate's NEES stays that of a consistent one."""
    cfg = {"config": MekfConfig(dead_reckoning="off")} if backend == "mekf" else {}
    ratio = []
    for seed in (0, 1):
        ds = vanav.simulate("exp1-partial-lock", seed=seed)
        tr = vanav.run(ds, backend, **cfg)
        ratio.append(np.mean(tr.nis["dvl_beam"].value) / (np.mean(tr.nis["dvl"].value) / 3.0))
        assert 3.5 < vanav.evaluate(tr, ds.truth).metrics["nees_mean"] < 8.0  # 6 dof
    assert 0.8 < np.mean(ratio) < 1.25, ratio


def test_a_beam_that_is_not_finite_is_left_out_and_counted(tmp_path):
    ds = vanav.simulate("exp1-partial-lock", seed=3).between(20.0, 50.0)
    out = ds.save(tmp_path / "m")
    path = out / "dvl.csv"
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = [ln.split(",") for ln in lines[1:]]
    vb = [header.index(f"beam{k}_valid") for k in range(4)]
    partial = [i for i, r in enumerate(rows) if r[header.index("valid")] == "0" and sum(int(float(r[j])) for j in vb) >= 2]
    i = partial[0]
    k = next(k for k in range(4) if rows[i][vb[k]] == "1")
    rows[i][header.index(f"beam{k}")] = "nan"
    path.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        back = vanav.load(out)
    assert any(f"non-finite or impossible beam{k}" in str(w.message) for w in caught)
    assert len(back.dvl) == len(ds.dvl)  # the row kept
    assert not back.dvl[f"beam{k}_valid"][i] > 0.5 and np.isnan(back.dvl[f"beam{k}"][i])
    a, b = vanav.run(ds).stats.streams["dvl"], vanav.run(back).stats.streams["dvl"]
    assert b.beams_used == a.beams_used - 1 or b.beam_pings == a.beam_pings - 1


def test_beams_travel_through_a_bag(tmp_path):
    from vanav.io.bag import write_bag

    ds = vanav.simulate("exp1-partial-lock", seed=0).between(20.0, 60.0)
    back = vanav.load(write_bag(ds, tmp_path / "m.mcap", "mcap"))
    cols = [f"beam{k}" for k in range(4)]
    ok = ds.dvl[[f"{c}_valid" for c in cols]] > 0.5
    np.testing.assert_array_equal(back.dvl[[f"{c}_valid" for c in cols]] > 0.5, ok)
    np.testing.assert_allclose(back.dvl[cols][ok], ds.dvl[cols][ok], rtol=0, atol=1e-12)
    assert vanav.run(back).stats.streams["dvl"].beam_pings == vanav.run(ds).stats.streams["dvl"].beam_pings > 100


def test_the_beam_variance_is_the_one_whose_four_beam_solution_has_the_dvls_sigma():
    """Four beams of variance s^2 solve to a horizontal variance s^2 / (2 sin^2 22.5 deg)."""
    C = BEAM_VARIANCE_FACTOR * np.linalg.inv(A50_BEAMS.T @ A50_BEAMS)
    assert C[0, 0] == pytest.approx(1.0) and C[1, 1] == pytest.approx(1.0)


def test_beams_that_solve_to_an_impossible_velocity_are_not_used():
    """A ping's beams each within the DVL's range but solving to a speed it cannot measure (one
    corrupted beam: the geometry multiplies it) are left out, as a full ping of that speed is."""
    from vanav.models import DvlModel

    dvl = DvlModel()
    v = np.array([0.8, -0.2, 0.05])
    b = A50_BEAMS @ v
    assert len(dvl.beam_aids(b, [True, True, True, False])) == 3
    b[0] = 3.0
    assert dvl.beam_aids(b, [True, True, True, False]) == []
    assert len(dvl.beam_aids(b, [True, True, False, False])) == 2  # two beams: no velocity to check
    assert dvl.beam_reject_reason(b, [True, True, True, False]) == "over_speed"
    b[0] = 50.0  # one beam beyond the range, and a ping over the sea floor's range: the full ping's reasons
    assert dvl.beam_reject_reason(b, [True, True, False, False]) == "over_speed"
    assert dvl.beam_reject_reason(A50_BEAMS @ v, [True, True, True, False], altitude=80.0) == "altitude"


def _beams_by_marching(p, R, model, step=0.002):
    """Independent of ``beam_geometry``: march each beam in small steps until it is below the sea
    floor or past the quay's face, and measure the incidence on the floor by finite differences."""
    import math

    from vanav.sim.scenarios import FACING
    from vanav.sim.sensors import MAX_BEAM_INCIDENCE_RAD, seafloor_depth

    quay = np.array([math.cos(FACING), math.sin(FACING), 0.0])
    lost = []
    p0 = p + R @ model.lever_arm
    for b in A50_BEAMS @ model.R_dvl_to_body.T:
        d = R @ b
        r = 0.0
        while True:
            r += step
            q = p0 + r * d
            if q @ quay >= 0.0:  # the wall first
                lost.append(True)
                break
            if q[2] >= seafloor_depth(q):
                e = 1e-3
                gn = (seafloor_depth(q + [e, 0, 0]) - seafloor_depth(q - [e, 0, 0])) / (2 * e)
                ge = (seafloor_depth(q + [0, e, 0]) - seafloor_depth(q - [0, e, 0])) / (2 * e)
                nrm = np.array([gn, ge, -1.0]) / math.sqrt(gn * gn + ge * ge + 1.0)
                lost.append(math.acos(-d @ nrm) > MAX_BEAM_INCIDENCE_RAD)
                break
    return np.array(lost)


def test_the_harbor_loses_the_beams_that_meet_the_quay_wall_or_a_steep_flank():
    """The simulator traces each of the A50's four beams: alongside the quay the beams towards it
    meet the wall before the floor; on the rock shoal's flank the beams pointing up the slope
    meet the rock beyond 55 deg; in the open basin none is lost. Checked against marching each
    beam in 2-mm steps."""
    import math
    from types import SimpleNamespace

    from vanav.geometry import euler_to_rot
    from vanav.models import DvlModel
    from vanav.sim.scenarios import FACING, _dock_point, simulation_suite
    from vanav.sim.sensors import SHOAL, beam_geometry

    model = DvlModel.from_config(simulation_suite().dvl)
    sx, sy, height, radius = SHOAL
    cases = {  # (dock frame: out, along), heading: what must be lost
        "against the quay": ((-0.08, 10.0), FACING + math.pi / 2, "some"),
        "on the shoal's steepest flank": ((sx - radius, sy), FACING + math.pi / 2, "some"),
        "over the shoal's top": ((sx, sy), FACING, "none"),
        "in the basin": ((-60.0, 0.0), FACING + 0.3, "none"),
    }
    for name, ((out, along), psi, expect) in cases.items():
        n, e = _dock_point(out, along)
        p, R = np.array([n, e, 0.0]), euler_to_rot(0.01, -0.02, psi)
        lost, rng = beam_geometry(SimpleNamespace(p=p[None], R=R[None]), model)
        ref = _beams_by_marching(p, R, model)
        np.testing.assert_array_equal(lost[0], ref, err_msg=name)
        assert (lost[0].any() and not lost[0].all()) if expect == "some" else not lost[0].any(), name
        assert np.all(rng[0] > 0.1), name  # the slant range to the floor


def test_existing_missions_keep_their_data_and_the_shoal_loses_single_beams():
    """No beam of the earlier scenarios meets the wall or a steep flank, so their datasets are
    what they were (no beam columns); over the shoal 10-20 % of the pings are partial, and
    beam by beam they refresh the dead reckoning's hold."""
    assert "beam0" not in vanav.simulate("exp1-s3", seed=0).dvl.columns
    ds = vanav.simulate("exp1-shoal", seed=0)
    ok = ds.dvl[[f"beam{k}_valid" for k in range(4)]] > 0.5
    partial = (ds.dvl["valid"] < 0.5) & ok.any(axis=1)
    assert 0.10 < partial.mean() < 0.20
    beams, drop = vanav.run(ds), vanav.run(_drop(ds))
    cb, cd = beams.stats.streams["dvl"], drop.stats.streams["dvl"]
    assert cb.beam_pings >= 0.8 * partial.sum()
    assert cb.rejected.get("no_bottom_lock", 0) + cb.beam_pings == cd.rejected["no_bottom_lock"]
