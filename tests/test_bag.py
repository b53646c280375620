"""ROS bags in and out: the recorded system's topics, round trips, evo, foreign bags, bad bags."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import vanav
from vanav.cli import main
from vanav.errors import DataWarning, InputError
from vanav.io.bag import write_bag, write_odometry
from vanav.suite import save_suite

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def mission():
    """20 s of exp2, with an explicit initial state (a bag carries the RTK INS, not the exact truth)."""
    import dataclasses

    from vanav.geometry import quat_to_euler

    ds = vanav.simulate("exp2", seed=6).between(38.0, 58.0)
    tr = ds.truth
    init = dataclasses.replace(ds.suite.initial_state, t_s=float(ds.imu.t[0]), p_n_m=tuple(tr[["n", "e", "d"]][0]),
                               v_n_m_s=tuple(tr[["vn", "ve", "vd"]][0]),
                               rpy_deg=tuple(np.degrees(quat_to_euler(tr[["qw", "qx", "qy", "qz"]][0]))))
    return dataclasses.replace(ds, suite=ds.suite.replace(initial_state=init))


@pytest.mark.parametrize("fmt", ["bag1", "bag2", "mcap"])
def test_round_trip_gives_identical_streams_and_trajectories(tmp_path, mission, fmt):
    path = write_bag(mission, tmp_path / "m", fmt)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        back = vanav.load(path, suite=mission.suite)
    for name in ("imu", "dvl", "tag_pose", "tag_detections", "gnss"):
        assert getattr(back, name).equals(getattr(mission, name)), name
    np.testing.assert_allclose(back.rtk[["n", "e", "d"]], mission.rtk[["n", "e", "d"]], atol=1e-8)
    a, b = vanav.run(mission), vanav.run(back)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.sigma, b.sigma)


def test_bag_has_exactly_the_recorded_systems_topics_and_types(tmp_path, mission):
    from rosbags.highlevel import AnyReader

    path = write_bag(mission, tmp_path / "m", "bag1")
    with AnyReader([path]) as r:
        types = {c.topic: c.msgtype for c in r.connections}
    assert types == {
        "/adis_imu": "sensor_msgs/msg/Imu",
        "/dvl/data": "waterlinked_a50_ros_driver/msg/DVL",
        "/apriltag_bundle_pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/tag_detections": "apriltag_ros/msg/AprilTagDetectionArray",
        "/apriltag/detections": "apriltag_msgs/msg/AprilTagDetectionArray",  # vanav's: the corners, as ROS 2's node
        "/sbg/ekf_nav": "sbg_driver/msg/SbgEkfNav",
        "/sbg/ekf_euler": "sbg_driver/msg/SbgEkfEuler",
        "/gps/fix": "sensor_msgs/msg/NavSatFix",
    }


def _rmse_of(text: str) -> float:
    return float(re.search(r"rmse\s+([0-9.eE+-]+)", text).group(1))


@pytest.mark.slow
def test_evo_ape_agrees_with_vanav_eval_and_evo_traj_reads_the_odometry(tmp_path, mission, capsys):
    bag = write_bag(mission, tmp_path / "m2", "bag2")
    save_suite(mission.suite, tmp_path / "suite.toml")
    assert main(["run", str(bag), "--suite", str(tmp_path / "suite.toml"), "-o", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    printed = float(re.search(r"3-D position \(APE\): RMSE ([0-9.]+) m", out).group(1))
    r = subprocess.run([str(BIN / "evo_ape"), "tum", str(tmp_path / "out" / "truth.tum"), str(tmp_path / "out" / "trajectory.tum")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # evo's command line on vanav's TUM files, against vanav's evaluation of the run it printed
    ours = vanav.evaluate(vanav.load_trajectory(tmp_path / "out"), vanav.load(bag, suite=tmp_path / "suite.toml").truth)
    assert _rmse_of(r.stdout) == pytest.approx(ours.metrics["ape_rmse_m"], abs=1e-6)
    assert printed == pytest.approx(ours.metrics["ape_rmse_m"], abs=5e-5)
    odo = tmp_path / "out" / "odometry"
    r = subprocess.run([str(BIN / "evo_traj"), "bag2", str(odo), "/vanav/mekf/odometry"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr + r.stdout
    n = int(re.search(r"(\d+) poses", r.stdout).group(1))
    assert n == len(mission.imu)


def _batch_se(x: np.ndarray, batches: int = 10) -> float:
    """Standard error of the mean of a serially correlated series (batch means)."""
    x = x[np.isfinite(x)]
    m = x.size // batches
    return float(np.std(x[: m * batches].reshape(batches, m).mean(axis=1), ddof=1) / np.sqrt(batches))


def test_the_rtk_ins_reports_its_accuracy_and_the_nees_adds_it(tmp_path, mission):
    """The RTK INS read from the bag carries the accuracies its messages report, and evaluation adds
    them: the exact truth (a near-zero covariance) against it has the chi-square NEES of the
    reference's own noise (6 dof: mean 6, 95 % in the band), through the Euler-angle mapping."""
    from vanav.evaluate import reference_covariance
    from vanav.trajectory import Trajectory

    back = vanav.load(write_bag(mission, tmp_path / "m", "mcap"), suite=mission.suite)
    ref = back.truth
    assert ref is back.rtk
    np.testing.assert_allclose(ref[["sn", "se", "sd", "sroll", "spitch", "syaw"]],
                               mission.rtk[["sn", "se", "sd", "sroll", "spitch", "syaw"]], rtol=1e-12)
    tr = mission.truth
    n = len(tr)
    x = np.column_stack([tr[["n", "e", "d", "vn", "ve", "vd"]], np.zeros((n, 3)), tr[["qw", "qx", "qy", "qz"]], np.zeros((n, 3))])
    exact = Trajectory(tr.t.copy(), x, np.full((n, 9), 1e-6), np.full(n, "tag"), "truth", cov_pa=np.tile(np.eye(6) * 1e-12, (n, 1, 1)))
    r = vanav.evaluate(exact, ref)
    assert r.metrics["samples"] > 900
    assert r.metrics["nees_mean"] == pytest.approx(6.0, abs=4 * np.sqrt(12.0 / r.metrics["samples"]))
    assert r.metrics["nees_in_band"] == pytest.approx(0.95, abs=0.02)
    assert "heading 0.200 deg" in r.metrics["reference_cov"]
    # the mapping of Euler-angle accuracies to body axes: at roll 0 and pitch 0 it is the identity
    flat = vanav.streams.Table(("t", "n", "e", "d", "qw", "qx", "qy", "qz", "sroll", "spitch", "syaw"),
                               [[0.0, 0, 0, 0, np.cos(0.5), 0, 0, np.sin(0.5), 0.01, 0.02, 0.03]])
    np.testing.assert_allclose(np.diag(reference_covariance(flat)[0])[3:], [1e-4, 4e-4, 9e-4], rtol=1e-12)
    # taken as exact, the reference's noise makes the perfect estimate look hundreds of times too confident
    assert vanav.evaluate(exact, ref, reference_cov=False).metrics["nees_mean"] > 1e6


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_one_mission_from_its_directory_and_from_its_bag_is_equally_consistent(tmp_path, seed):
    """The same run of exp2 judged against the exact truth (its directory) and against the RTK INS
    of its bag, with the reported covariance added, gives the same mean NEES within the sampling
    noise (batch means of both series); with the noisy reference taken as exact it was hundreds of
    times off. Where the estimate's own NEES is off the dimension the two views differ by
    construction: the reference's own, consistent noise dilutes the estimate's share of the NEES,
    pulling the reference's view towards 6; the test allows that pull and no more."""
    ds = vanav.simulate("exp2", seed=seed)
    back = vanav.load(write_bag(ds, tmp_path / "m", "mcap"), suite=ds.suite)
    tr = vanav.run(back)
    a, b = vanav.evaluate(tr, ds.truth), vanav.evaluate(tr, back.truth)
    assert a.metrics["reference_cov"] == "" and b.metrics["reference_cov"]
    se = np.hypot(_batch_se(a.nees), _batch_se(b.nees))
    # the reference's view lies between the exact one and the dimension (6), where the
    # reference's own consistent share pulls it, within the sampling noise
    lo, hi = sorted((a.metrics["nees_mean"], 6.0))
    assert lo - 3 * se < b.metrics["nees_mean"] < hi + 3 * se, (a.metrics["nees_mean"], b.metrics["nees_mean"], se)
    assert abs(a.metrics["nees_mean"] - b.metrics["nees_mean"]) < 3 * se + abs(6.0 - a.metrics["nees_mean"])
    assert min(a.metrics["nees_in_band"], b.metrics["nees_in_band"]) > 0.9
    assert vanav.evaluate(tr, back.truth, reference_cov=False).metrics["nees_mean"] > 100 * a.metrics["nees_mean"]
    # the noisy reference's path is not lengthened by its noise: the drift's distance is the truth's
    assert b.metrics["distance_m"] == pytest.approx(a.metrics["distance_m"], rel=0.03)

def test_a_bag_written_by_another_tool_reads_through_the_topic_map(tmp_path):
    # A third party's recording: the standard rosbags writer, its own copy of the DVL type, other topics.
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg("int64 id\nfloat64 velocity\nfloat64 distance\nfloat64 rssi\nfloat64 nsd\nbool valid\n",
                                      "waterlinked_a50_ros_driver/msg/DVLBeam"))
    store.register(get_types_from_msg("std_msgs/Header header\nfloat64 time\ngeometry_msgs/Vector3 velocity\nfloat64 fom\n"
                                      "float64 altitude\nwaterlinked_a50_ros_driver/DVLBeam[] beams\nbool velocity_valid\n"
                                      "int64 status\nstring form\n", "waterlinked_a50_ros_driver/msg/DVL"))
    T = store.types
    t0 = 1_700_000_000_000_000_000
    path = tmp_path / "foreign"
    with Writer(path, version=8) as w:
        ci = w.add_connection("/sensors/imu", "sensor_msgs/msg/Imu", typestore=store)
        cd = w.add_connection("/sensors/dvl", "waterlinked_a50_ros_driver/msg/DVL", typestore=store)
        V = T["geometry_msgs/msg/Vector3"]
        for k in range(500):
            ns = t0 + k * 4_000_000
            st = ns - 8_000_000 if k == 101 else ns  # one header stamp older than its predecessor's
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=st // 10**9, nanosec=st % 10**9), frame_id="imu_link")
            msg = T["sensor_msgs/msg/Imu"](header=hdr, orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                                           orientation_covariance=np.zeros(9), angular_velocity=V(x=0.0, y=0.0, z=0.002 * k),
                                           angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=0.1, y=0.0, z=-9.8),
                                           linear_acceleration_covariance=np.zeros(9))
            w.write(ci, ns, store.serialize_cdr(msg, "sensor_msgs/msg/Imu"))
            if k % 25 == 0:
                dvl = T["waterlinked_a50_ros_driver/msg/DVL"](header=hdr, time=100.0, velocity=V(x=0.5, y=0.0, z=0.0), fom=0.002,
                                                              altitude=3.0, beams=[], velocity_valid=True, status=0, form="json_v2")
                w.write(cd, ns + 1, store.serialize_cdr(dvl, "waterlinked_a50_ros_driver/msg/DVL"))
    (tmp_path / "suite.toml").write_text('[topics]\nimu = "/sensors/imu"\ndvl = "/sensors/dvl"\n')
    with pytest.warns(DataWarning, match="header stamp earlier than the previous one"):
        ds = vanav.load(path, suite=tmp_path / "suite.toml")
    assert len(ds.imu) == 499 and ds.imu.t[0] == 0.0 and ds.t0_ns == t0 and np.all(np.diff(ds.imu.t) > 0)
    assert ds.imu["wz"][10] == pytest.approx(0.02) and ds.imu["ax"][3] == pytest.approx(0.1)
    assert ds.faults[0].lines == (101,)
    assert len(ds.dvl) == 20 and np.all(ds.dvl["valid"] == 1) and ds.dvl["vx"][0] == 0.5
    assert ds.tag_pose is None and ds.truth is None


def test_duplicate_and_out_of_order_stamps_are_dropped_and_reported(tmp_path, mission):
    import dataclasses

    imu = mission.imu.data.copy()
    imu = np.insert(imu, 10, imu[10], axis=0)  # a repeated stamp
    bad = dataclasses.replace(mission, imu=vanav.streams.Table(mission.imu.columns, imu))
    path = write_bag(bad, tmp_path / "dup", "bag2")
    with pytest.warns(DataWarning, match="repeated header stamp"):
        back = vanav.load(path, suite=mission.suite)
    assert back.imu.equals(mission.imu)
    assert [f.reason for f in back.faults] == ["a repeated header stamp"]


def test_not_a_bag_truncated_bag_and_missing_topic_give_one_line_errors(tmp_path, mission):
    fake = tmp_path / "notes.bag"
    fake.write_text("this is not a bag\n")
    with pytest.raises(InputError, match=r"notes.bag: not a readable ROS bag"):
        vanav.load(fake)
    good = write_bag(mission, tmp_path / "m", "bag1")
    data = good.read_bytes()
    head = tmp_path / "head.bag"
    head.write_bytes(data[:200])  # nothing intact
    with pytest.raises(InputError, match=r"head.bag: not a readable ROS bag .*no intact message"):
        vanav.load(head, suite=mission.suite)
    import dataclasses

    suite = dataclasses.replace(mission.suite, topics=dataclasses.replace(mission.suite.topics, imu="/imu/data"))
    with pytest.raises(InputError) as err:
        vanav.load(good, suite=suite)
    msg = str(err.value)
    assert "required topic /imu/data ([topics] imu) missing" in msg and "/adis_imu" in msg and "/dvl/data" in msg and "\n" not in msg


def _odometry(path):
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as r:
        out = {}
        for conn in r.connections:
            out[conn.topic] = [r.deserialize(raw, conn.msgtype) for _, _, raw in r.messages(connections=[conn])]
    return out


def _t_of(stamp, t0_ns: int) -> float:
    return (stamp.sec * 10**9 + stamp.nanosec - t0_ns) * 1e-9


@pytest.mark.parametrize("frames", ["ned", "ros"])
def test_odometry_follows_ros_conventions(tmp_path, mission, frames):
    from vanav.geometry import quat_to_euler, quat_to_rot
    from vanav.io.bagwrite import body_rates

    tr = vanav.run(mission)
    rates = body_rates(mission, tr)
    path = write_odometry({"mekf": tr}, tmp_path / "odo", "bag2", frames=frames, rates={"mekf": rates})
    topics = _odometry(path)
    msgs = topics["/vanav/mekf/odometry"]
    assert len(msgs) == len(tr) == len(topics["/tf"])
    k = 1000
    m = msgs[k]
    assert (m.header.frame_id, m.child_frame_id) == (("ned", "base_link_frd") if frames == "ned" else ("map", "base_link"))
    pos = np.array([m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z])
    o = m.pose.pose.orientation
    q = np.array([o.w, o.x, o.y, o.z])
    n, e, d = tr.p[k]
    yaw = quat_to_euler(tr.q[k])[2]
    if frames == "ned":
        np.testing.assert_allclose(pos, tr.p[k])
        np.testing.assert_allclose(quat_to_euler(q)[2], yaw, atol=1e-9)
    else:  # REP-103/105: x east, y north, z up; heading counter-clockwise from east
        np.testing.assert_allclose(pos, [e, n, -d])
        assert abs(np.angle(np.exp(1j * (quat_to_euler(q)[2] - (np.pi / 2 - yaw))))) < 1e-9
        # the body's x axis (forward) is the same physical direction in both conventions
        fwd_enu = quat_to_rot(q)[:, 0]
        fwd_ned = quat_to_rot(tr.q[k])[:, 0]
        np.testing.assert_allclose(fwd_enu, [fwd_ned[1], fwd_ned[0], -fwd_ned[2]], atol=1e-12)
    # orientation covariance about the parent's axes: the variance of a body-fixed direction u
    # of the error is the same whichever axes it is written in
    C = np.asarray(m.pose.covariance).reshape(6, 6)
    C_body = tr.cov_pa[k][3:, 3:]
    R = quat_to_rot(q)
    for u in np.eye(3):
        assert (R @ u) @ C[3:, 3:] @ (R @ u) == pytest.approx(u @ C_body @ u, rel=1e-9)
    assert np.trace(C[:3, :3]) == pytest.approx(np.trace(tr.cov_pa[k][:3, :3]), rel=1e-12)
    # twist in the child frame: linear velocity and the bias-corrected rate, with covariances
    v_c = np.array([m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z])
    w_c = np.array([m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z])
    v_parent = tr.v[k] if frames == "ned" else np.array([tr.v[k][1], tr.v[k][0], -tr.v[k][2]])
    np.testing.assert_allclose(R @ v_c, v_parent, atol=1e-9)
    w_frd = mission.imu[["wx", "wy", "wz"]][np.searchsorted(mission.imu.t, tr.t[k] - 1e-9)] @ mission.suite.imu.R_imu_to_body.T \
        - tr.b_gyro[k]
    np.testing.assert_allclose(w_c, w_frd if frames == "ned" else w_frd * [1, -1, -1], atol=1e-12)
    Ct = np.asarray(m.twist.covariance).reshape(6, 6)
    assert np.all(np.diag(Ct)[3:] > 0) and np.diag(Ct)[3:] == pytest.approx(rates[1])
    assert np.trace(Ct[:3, :3]) == pytest.approx(np.sum(tr.sigma[k, 3:6] ** 2), rel=1e-9)
    tf = topics["/tf"][k].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == (m.header.frame_id, m.child_frame_id)
    np.testing.assert_allclose([tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z], pos)
    # the integrity beside it: once a second, the trajectory's own hpl95_m and trust_s
    integ = topics["/vanav/mekf/integrity"]
    trust, alert = tr.trust()
    assert abs(len(integ) - (tr.t[-1] - tr.t[0])) <= 2
    for msg in integ[::5]:
        st = msg.status[0]
        j = int(np.searchsorted(tr.t, _t_of(msg.header.stamp, tr.t0_ns) - 1e-6))
        vals = {v.key: float(v.value) for v in st.values}
        assert st.name == "vanav/mekf/integrity" and st.level == (2 if alert[j] else 0) and vals["limit_m"] == 1.0
        assert vals["hpl95_m"] == pytest.approx(tr.hpl95[j], rel=1e-3) and vals["trust_s"] == pytest.approx(trust[j], rel=1e-3)


@pytest.mark.slow
def test_simulate_writes_bags_from_the_command_line(tmp_path, capsys):
    assert main(["simulate", "exp1-s1", "-o", str(tmp_path / "s1"), "--format", "mcap"]) == 0
    assert (tmp_path / "s1" / "metadata.yaml").exists() and (tmp_path / "s1.suite.toml").exists()
    ds = vanav.load(tmp_path / "s1", suite=tmp_path / "s1.suite.toml")
    assert len(ds.imu) == 45001 and ds.tag_pose is None


@pytest.mark.parametrize("fmt", ["bag1", "mcap"])
def test_a_truncated_bag_reads_what_is_intact_and_says_where_it_ends(tmp_path, mission, fmt):
    path = write_bag(mission, tmp_path / "m", fmt)
    f = path if fmt == "bag1" else next(path.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.6)])  # the recorder lost power
    with pytest.warns(DataWarning, match=r"truncated or damaged bag .* read the \d+ intact messages, which end at byte \d+ of"):
        back = vanav.load(path, suite=mission.suite)
    n = len(back.imu)
    assert 0.5 * len(mission.imu) < n < 0.65 * len(mission.imu)
    np.testing.assert_array_equal(back.imu.data, mission.imu.data[:n])  # the intact part is exact
    for name in ("dvl", "tag_pose", "tag_detections"):  # every stream up to the cut, as recorded in time order
        tab = getattr(back, name)
        assert tab.t[-1] > back.imu.t[-1] - 0.5 and tab.equals(getattr(mission, name).between(-1, tab.t[-1] + 1e-9))
    tr = vanav.run(back)  # and it navigates
    assert len(tr) == n


def test_a_topic_of_the_wrong_type_is_named(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg("float64 depth\n", "acme_msgs/msg/Sonar"))
    path = tmp_path / "acme"
    with Writer(path, version=8) as w:
        c = w.add_connection("/adis_imu", "acme_msgs/msg/Sonar", typestore=store)
        w.write(c, 1, store.serialize_cdr(store.types["acme_msgs/msg/Sonar"](depth=3.0), "acme_msgs/msg/Sonar"))
    with pytest.raises(InputError, match=r"topic /adis_imu \(\[topics\] imu\) has type acme_msgs/msg/Sonar; vanav reads imu from sensor_msgs/msg/Imu"):
        vanav.load(path)


@pytest.mark.parametrize("fmt", ["bag1", "bag2"])
def test_a_bag_is_loaded_with_the_suite_beside_it(tmp_path, mission, fmt):
    # vanav simulate writes INPUT.suite.toml beside a bag; vanav run and vanav detect both find it
    path = write_bag(mission, tmp_path / "m", fmt)
    with pytest.warns(DataWarning, match="no suite.toml"):
        paper = vanav.load(path)
    save_suite(mission.suite, Path(str(path) + ".suite.toml"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        ds = vanav.load(path)
    assert ds.suite.initial_state == mission.suite.initial_state != paper.suite.initial_state
    assert ds.suite.imu == mission.suite.imu
