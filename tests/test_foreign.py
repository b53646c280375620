"""Foreign inputs: what a new user brings from their own boat.

A ROS 2 recording written here with standard message types only (``sensor_msgs/Imu`` in REP-103
FLU axes, the DVL as ``TwistWithCovarianceStamped``, tag poses as ``PoseStamped``, GNSS as
``NavSatFix``, a ``nav_msgs/Odometry`` reference in ENU/FLU), on the user's own topic names, with
topics vanav has never heard of; CSVs with nanosecond stamps and a byte-order mark; a suite with
a typo; Kalibr files. Each gives the right result or one line naming the culprit.
"""

from __future__ import annotations

import codecs
import dataclasses
import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

import vanav
from vanav.cli import main
from vanav.errors import DataWarning, InputError
from vanav.geometry import euler_to_rot, quat_to_euler, quat_to_rot, rot_to_quat
from vanav.models.tags import R_OPTICAL_FROM_FORWARD, TagBundleModel
from vanav.suite import load_suite, save_suite

_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED <-> ENU
_FLU = np.diag([1.0, -1.0, -1.0])  # FRD <-> FLU
TOPICS = {"imu": "/imu/data", "dvl": "/dvl/twist", "tag_pose": "/fiducials/bundle", "gnss": "/gnss/fix",
          "reference": "/ground_truth/odom"}


@pytest.fixture(scope="module")
def mission():
    """20 s of exp2 from a tag-aided stretch, as a dataset directory and in memory."""
    return vanav.simulate("exp2", seed=3).between(60.0, 80.0)


def _store():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg("float64 depth\nfloat32[] ranges\n", "acme_msgs/msg/Sonar"))
    return store


def write_foreign_bag(ds, path: Path) -> Path:
    """The mission as another system records it (MCAP, standard types, REP-103 axes)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    st = _store()
    T = st.types
    t0 = ds.t0_ns

    def header(t, frame):
        ns = int(t0 + round(t * 1e9))
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                        frame_id=frame), ns

    def vec(v):
        return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(q):
        return T["geometry_msgs/msg/Quaternion"](w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3]))

    def point(p):
        return T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))

    msgs = []
    R_ib = ds.suite.imu.R_imu_to_body
    for row in ds.imu.data:  # an IMU aligned with the body, in FLU axes: +9.81 on z at rest
        f = _FLU @ (R_ib @ row[1:4])
        w = _FLU @ (R_ib @ row[4:7])
        h, ns = header(row[0], "imu_link")
        cov = np.eye(3).reshape(9) * 1e-6
        msgs.append((ns, TOPICS["imu"], "sensor_msgs/msg/Imu", T["sensor_msgs/msg/Imu"](
            header=h, orientation=quat([1, 0, 0, 0]), orientation_covariance=np.r_[-1.0, np.zeros(8)],
            angular_velocity=vec(w), angular_velocity_covariance=cov, linear_acceleration=vec(f),
            linear_acceleration_covariance=cov)))
    for row in ds.dvl.data:
        h, ns = header(row[0], "dvl_link")
        cov = np.zeros(36)
        cov[0] = -1.0 if row[4] == 0 else 1e-4  # -1: the driver's mark of an invalid velocity
        tw = T["geometry_msgs/msg/Twist"](linear=vec(_FLU @ row[1:4]), angular=vec([0, 0, 0]))  # REP-103 axes
        msgs.append((ns, TOPICS["dvl"], "geometry_msgs/msg/TwistWithCovarianceStamped",
                     T["geometry_msgs/msg/TwistWithCovarianceStamped"](
                         header=h, twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=cov))))
    tp = ds.tag_pose
    for row in tp.data[tp["n_tags"] >= 2]:  # the front end publishes bundle poses of two or more tags only
        h, ns = header(row[0], "camera_optical")
        msgs.append((ns, TOPICS["tag_pose"], "geometry_msgs/msg/PoseStamped", T["geometry_msgs/msg/PoseStamped"](
            header=h, pose=T["geometry_msgs/msg/Pose"](position=point(row[1:4]), orientation=quat(row[4:8])))))
    status = T["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
    for row in ds.gnss.data:
        h, ns = header(row[0], "gnss")
        msgs.append((ns, TOPICS["gnss"], "sensor_msgs/msg/NavSatFix", T["sensor_msgs/msg/NavSatFix"](
            header=h, status=status, latitude=row[1], longitude=row[2], altitude=row[3],
            position_covariance=np.diag([2.25, 2.25, 9.0]).reshape(9), position_covariance_type=2)))
    tr = ds.truth
    for row in tr.data:  # the reference as robot_localization writes it: map ENU, base_link FLU
        h, ns = header(row[0], "map")
        R = _ENU @ quat_to_rot(row[7:11]) @ _FLU
        v_flu = _FLU @ (quat_to_rot(row[7:11]).T @ row[4:7])
        pose = T["geometry_msgs/msg/Pose"](position=point(_ENU @ row[1:4]), orientation=quat(rot_to_quat(R)))
        msgs.append((ns, TOPICS["reference"], "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](
            header=h, child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=vec(v_flu), angular=vec([0, 0, 0])), covariance=np.zeros(36)))))
    for k in range(20):  # topics vanav has never heard of
        h, ns = header(ds.imu.t[0] + k, "sonar")
        msgs.append((ns, "/acme/sonar", "acme_msgs/msg/Sonar", T["acme_msgs/msg/Sonar"](depth=3.0 + k,
                                                                                        ranges=np.ones(3, np.float32))))
        msgs.append((ns, "/rosout_agg", "std_msgs/msg/String", T["std_msgs/msg/String"](data=f"log {k}")))
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for ns, topic, kind, msg in sorted(msgs, key=lambda m: m[0]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, kind, typestore=st)
            w.write(conns[topic], ns, st.serialize_cdr(msg, kind))
    return path


def foreign_suite(ds, path: Path, rotation=(180.0, 0.0, 0.0), **topics) -> Path:
    """The user's suite: their topics, their IMU's axes."""
    tmap = dict(TOPICS, **topics)
    t = dataclasses.replace(ds.suite.topics, imu=tmap["imu"], dvl=tmap["dvl"], tag_pose=tmap["tag_pose"],
                            gnss=tmap["gnss"], reference=tmap["reference"], tag_detections="/none", rtk_nav="/none",
                            rtk_euler="/none")
    imu = dataclasses.replace(ds.suite.imu, rotation_rpy_deg=rotation)
    save_suite(ds.suite.replace(topics=t, imu=imu, initial_state=None), path)
    return path


@pytest.fixture(scope="module")
def foreign(mission, tmp_path_factory):
    root = tmp_path_factory.mktemp("foreign")
    bag = write_foreign_bag(mission, root / "boat")
    return mission, bag, foreign_suite(mission, root / "boat.toml")


def test_a_standard_ros2_recording_with_its_own_topics_reads_as_the_mission(foreign):
    mission, bag, suite = foreign
    with pytest.warns(DataWarning, match=r"no /none; assuming 2 tags"):
        ds = vanav.load(bag, suite=suite)
    # the IMU in FLU, rotated by [imu] rotation_rpy_deg = [180, 0, 0], is the body's again
    body = mission.imu[["ax", "ay", "az"]] @ mission.suite.imu.R_imu_to_body.T
    np.testing.assert_allclose(ds.imu[["ax", "ay", "az"]] @ ds.suite.imu.R_imu_to_body.T, body, atol=1e-12)
    np.testing.assert_allclose(ds.imu.t, mission.imu.t, atol=2e-9)
    np.testing.assert_array_equal(ds.dvl["valid"], mission.dvl["valid"])
    np.testing.assert_allclose(ds.dvl[["vx", "vy", "vz"]], mission.dvl[["vx", "vy", "vz"]])
    assert len(ds.tag_pose) == int(np.sum(mission.tag_pose["n_tags"] >= 2))
    assert "sigma_m" in ds.gnss and np.allclose(ds.gnss["sigma_m"], 1.5)
    # the ENU/FLU Odometry reference is the NED/FRD truth
    np.testing.assert_allclose(ds.truth[["n", "e", "d"]], mission.truth[["n", "e", "d"]], atol=1e-9)
    np.testing.assert_allclose(ds.truth[["vn", "ve", "vd"]], mission.truth[["vn", "ve", "vd"]], atol=1e-9)
    dq = np.abs(np.sum(ds.truth[["qw", "qx", "qy", "qz"]] * mission.truth[["qw", "qx", "qy", "qz"]], axis=1))
    assert np.all(dq > 1 - 1e-12)
    # the unknown topics are listed, not read
    uses = {t: use for t, _, _, use in ds.recording.topics}
    assert uses["/acme/sonar"] == "" and uses["/rosout_agg"] == "" and uses[TOPICS["imu"]] == "imu"
    assert ds.recording.imu_frame_id == "imu_link"


def test_run_and_eval_on_the_foreign_bag(foreign, tmp_path, capsys):
    mission, bag, suite = foreign
    out = tmp_path / "out"
    assert main(["run", str(bag), "--suite", str(suite), "-o", str(out), "--frames", "ros"]) == 0
    printed = capsys.readouterr().out
    rmse = float(re.search(r"horizontal position: RMSE ([\d.]+) m", printed).group(1))
    assert rmse < 0.15  # tag-aided: centimetres, as on the simulator's own files
    assert list((out / "odometry").glob("*.mcap"))  # MCAP in, MCAP out (a bag folder, as the input)
    # the reference topic and the truth give the same evaluation
    assert main(["eval", str(out), f"{bag}:{TOPICS['reference']}"]) == 0
    via_topic = capsys.readouterr().out
    ds_dir = tmp_path / "m"
    mission.save(ds_dir)
    assert main(["eval", str(out), str(ds_dir)]) == 0
    via_truth = capsys.readouterr().out
    pick = lambda s: re.search(r"RMSE ([\d.]+) m, 95% ([\d.]+) m", s).groups()  # noqa: E731
    assert pick(via_topic) == pick(via_truth)
    assert f"RMSE {rmse:.3f} m" in via_truth


def test_info_lists_the_topics_and_the_effective_suite(foreign, capsys):
    _, bag, suite = foreign
    assert main(["info", str(bag), "--suite", str(suite)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"/acme/sonar\s+acme_msgs/msg/Sonar\s+20\s+not used", out)
    assert re.search(r"/dvl/twist\s+geometry_msgs/msg/TwistWithCovarianceStamped\s+\d+\s+read as dvl", out)
    assert re.search(r"\[imu\] rotation_rpy_deg\s+= \[180.0, 0.0, 0.0\]\s+\(.*boat.toml\)", out)
    assert re.search(r"\[camera\] pixel_sigma\s+= 0.2", out)


def test_an_imu_in_rep103_axes_stops_with_the_rotation_to_set(foreign, tmp_path, capsys):
    mission, bag, _ = foreign
    suite = foreign_suite(mission, tmp_path / "no-rotation.toml", rotation=(0.0, 0.0, 0.0))
    assert main(["run", str(bag), "--suite", str(suite), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # the one error line, after the warnings
    assert err.startswith("vanav: error:") and "frame_id 'imu_link'" in err
    assert "set [imu] rotation_rpy_deg = [180, 0, 0] (a roll of 180 deg: REP-103 FLU axes" in err
    assert not (tmp_path / "out" / "trajectory.csv").exists()


def test_the_imu_frame_named_in_the_suite_is_checked(foreign, tmp_path):
    mission, bag, _ = foreign
    path = foreign_suite(mission, tmp_path / "s.toml")
    text = re.sub(r'(?m)^frame_id = ""$', 'frame_id = "imu_frd"', path.read_text(), count=1)
    path.write_text(text)
    with pytest.raises(InputError, match=r"frame_id 'imu_link', but \[imu\] frame_id is 'imu_frd'"):
        vanav.load(bag, suite=path)


def test_a_stream_mapped_to_a_topic_of_another_kind_is_named(foreign, tmp_path):
    mission, bag, _ = foreign
    path = foreign_suite(mission, tmp_path / "s.toml", dvl="/acme/sonar")
    with pytest.raises(InputError, match=r"topic /acme/sonar \(\[topics\] dvl\) has type acme_msgs/msg/Sonar; vanav "
                                         r"reads dvl from .*TwistWithCovarianceStamped"):
        vanav.load(bag, suite=path)


def test_a_suite_typo_is_named_with_the_key_meant(tmp_path, capsys):
    ds = vanav.simulate("exp2", seed=1).between(60.0, 62.0)
    ds.save(tmp_path / "m")
    toml = (tmp_path / "m" / "suite.toml").read_text()
    toml = re.sub(r"(?ms)^lever_arm_m = \[.*?\]", "lever_arm = [1.2, 0.1, 0.5]", toml)
    toml = re.sub(r"(?ms)^\[site\]\n(.*?)(?=^\[)", "", toml)  # and no [site]
    (tmp_path / "m" / "suite.toml").write_text(toml)
    assert main(["info", str(tmp_path / "m")]) == 0
    cap = capsys.readouterr()
    assert "[dvl] lever_arm: unknown key, kept but not used (did you mean lever_arm_m?)" in cap.err
    assert re.search(r"\[dvl\] lever_arm_m\s+= \[0.0, 0.0, 0.0\]\s+\(default\)", cap.out)
    assert re.search(r"\[dvl\] lever_arm\s+= \[1.2, 0.1, 0.5\]\s+\(.*unknown key, not used\)", cap.out)
    assert main(["run", str(tmp_path / "m"), "-o", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "did you mean lever_arm_m?" in err
    assert "no [site] latitude_deg; gravity is computed for the paper's latitude 63.4396 deg (Trondheim)" in err


def test_a_spreadsheet_csv_with_a_bom_and_nanosecond_stamps(tmp_path, capsys):
    ds = vanav.simulate("exp2", seed=1).between(60.0, 64.0)
    ds.save(tmp_path / "m")
    t0 = ds.t0_ns
    for f in (tmp_path / "m").glob("*.csv"):
        lines = f.read_text().splitlines()
        rows = [lines[0].replace("t,", "t_ns,", 1)]
        rows += [f"{t0 + round(float(r.split(',', 1)[0]) * 1e9)},{r.split(',', 1)[1]}" for r in lines[1:]]
        f.write_bytes(codecs.BOM_UTF8 + ("\r\n".join(rows) + "\r\n").encode())
    ref = vanav.run(ds)
    with pytest.warns(DataWarning) as rec:
        back = vanav.load(tmp_path / "m")
    said = " ".join(str(w.message) for w in rec)
    assert "skipped the UTF-8 byte-order mark" in said and "read column 't_ns' as nanoseconds" in said
    assert back.t0_ns == t0
    np.testing.assert_allclose(back.imu.t, ds.imu.t, atol=1e-9)
    tr = vanav.run(back)
    np.testing.assert_allclose(tr.p, ref.p, atol=1e-6)


# -- Kalibr ------------------------------------------------------------------------------------
KALIBR_IMU = """\
#Accelerometers
accelerometer_noise_density: 1.86e-03   #Noise density (continuous-time)
accelerometer_random_walk:   4.33e-04   #Bias random walk
#Gyroscopes
gyroscope_noise_density:     1.87e-04   #Noise density (continuous-time)
gyroscope_random_walk:       2.66e-05   #Bias random walk
rostopic:                    /imu0      #the IMU ROS topic
update_rate:                 200.0      #Hz (for discretization of the values above)
"""


def _camchain(R_ci, t_ci, model="radtan") -> str:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_ci, t_ci
    rows = "\n".join(f"  - [{', '.join(repr(float(v)) for v in r)}]" for r in T)
    return (f"cam0:\n  camera_model: pinhole\n  intrinsics: [461.629, 460.152, 362.680, 246.049]\n"
            f"  distortion_model: {model}\n  distortion_coeffs: [-0.27695497, 0.06712482, 0.00087538, 0.00011556]\n"
            f"  T_cam_imu:\n{rows}\n  timeshift_cam_imu: -8.121e-05\n  rostopic: /cam0/image_raw\n"
            f"  resolution: [752, 480]\n")


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -30.0])
def test_kalibr_files_become_a_suite(tmp_path, capsys, yaw_deg):
    # an IMU with FRD axes at the body origin; the camera looks along the body's heading yaw_deg,
    # 0.3 m ahead of the IMU: optical x right, y down, z along its view
    Rz = euler_to_rot(0.0, 0.0, np.radians(yaw_deg))  # the camera's forward-looking mount -> body
    R_ci = R_OPTICAL_FROM_FORWARD @ Rz.T  # IMU (= body) -> optical
    cam_in_imu = np.array([0.3, 0.05, -0.1])
    t_ci = -R_ci @ cam_in_imu
    (tmp_path / "imu.yaml").write_text(KALIBR_IMU)
    (tmp_path / "camchain-imucam.yaml").write_text(_camchain(R_ci, t_ci))
    out = tmp_path / "suite.toml"
    assert main(["suite", "import", "--kalibr-imu", str(tmp_path / "imu.yaml"),
                 "--kalibr-camchain", str(tmp_path / "camchain-imucam.yaml"), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "timeshift_cam_imu = -8.121e-05 s is not applied" in printed
    s = load_suite(out)
    assert (s.imu.accel_noise_density, s.imu.gyro_noise_density) == (1.86e-3, 1.87e-4)
    assert (s.imu.accel_random_walk, s.imu.gyro_random_walk, s.imu.rate_hz) == (4.33e-4, 2.66e-5, 200.0)
    assert s.topics.imu == "/imu0" and s.topics.images == "/cam0/image_raw"
    assert (s.camera.fx, s.camera.fy, s.camera.cx, s.camera.cy) == (461.629, 460.152, 362.680, 246.049)
    assert s.camera.distortion == (-0.27695497, 0.06712482, 0.00087538, 0.00011556, 0.0)
    assert s.camera.image_size == (752, 480)
    np.testing.assert_allclose(s.camera.rotation_rpy_deg, [0.0, 0.0, yaw_deg], atol=1e-7)
    model = TagBundleModel.from_config(s.tags, s.camera)
    np.testing.assert_allclose(model.R_b_cam, R_ci, atol=1e-9)  # the model's T_b^cam is Kalibr's T_cam_imu
    np.testing.assert_allclose(model.t_b_cam, t_ci, atol=1e-12)
    # the camera centre in the body frame, from the model's own chain, is where it was put
    np.testing.assert_allclose(-model.R_b_cam.T @ model.t_b_cam, cam_in_imu, atol=1e-12)


def test_kalibr_files_vanav_cannot_use_are_named(tmp_path, capsys):
    (tmp_path / "fisheye.yaml").write_text(_camchain(R_OPTICAL_FROM_FORWARD, np.zeros(3), model="equidistant"))
    assert main(["suite", "import", "--kalibr-camchain", str(tmp_path / "fisheye.yaml"), "-o", str(tmp_path / "s.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert "distortion_model 'equidistant'" in err and "\n" not in err
    (tmp_path / "imu.yaml").write_text(KALIBR_IMU.replace("gyroscope_random_walk", "gyro_rw"))
    assert main(["suite", "import", "--kalibr-imu", str(tmp_path / "imu.yaml"), "-o", str(tmp_path / "s.toml")]) == 2
    assert "missing key gyroscope_random_walk" in capsys.readouterr().err
    assert not (tmp_path / "s.toml").exists()


# -- evaluation against any reference ------------------------------------------------------------
def _line(n=400):
    """A reference going north at 1 m/s, then east: 10 Hz, level, heading along the track."""
    t = np.arange(n) * 0.1
    p = np.column_stack([np.minimum(t, 20.0), np.maximum(t - 20.0, 0.0), np.zeros(n)])
    v = np.gradient(p, t, axis=0)
    yaw = np.where(t < 20.0, 0.0, np.pi / 2)
    from vanav.geometry import euler_to_quat
    from vanav.streams import Table

    q = euler_to_quat(np.zeros(n), np.zeros(n), yaw)
    return Table(("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz"), np.column_stack([t, p, v, q]))


def _estimate(ref, R=np.eye(3), offset=np.zeros(3), drift=np.zeros(3)):
    from vanav.geometry import quat_mul
    from vanav.references import as_trajectory
    from vanav.streams import Table

    p = ref[["n", "e", "d"]] @ R.T + offset + np.outer(ref.t / ref.t[-1], drift)
    q = quat_mul(np.broadcast_to(rot_to_quat(R), (len(ref), 4)), ref[["qw", "qx", "qy", "qz"]])
    v = ref[["vn", "ve", "vd"]] @ R.T
    return as_trajectory(Table(ref.columns, np.column_stack([ref.t, p, v, q])), "est")


def test_alignment_removes_a_frame_offset_and_nothing_else():
    ref = _line()
    R = euler_to_rot(0.0, 0.0, np.radians(30.0))
    est = _estimate(ref, R, offset=np.array([5.0, -3.0, 0.5]))
    raw = vanav.evaluate(est, ref)
    assert raw.metrics["pos_max_m"] > 5.0
    for how in ("yaw", "se3"):
        m = vanav.evaluate(est, ref, align=how).metrics
        assert m["pos_max_m"] < 1e-9 and m["yaw_max_deg"] < 1e-7 and m["ape_rmse_m"] < 1e-9, how
    # a tilted frame: yaw alignment cannot remove it, SE(3) does
    tilt = euler_to_rot(np.radians(5.0), 0.0, 0.0)
    est = _estimate(ref, tilt)
    assert vanav.evaluate(est, ref, align="se3").metrics["ape_rmse_m"] < 1e-9
    assert vanav.evaluate(est, ref, align="yaw").metrics["ape_rmse_m"] > 0.1


def test_drift_is_the_final_error_per_distance_travelled():
    ref = _line()
    est = _estimate(ref, drift=np.array([0.3, 0.4, 0.0]))  # 0.5 m at the end of 39.9 m
    m = vanav.evaluate(est, ref).metrics
    assert m["distance_m"] == pytest.approx(39.9, abs=1e-9)
    assert m["drift_pct"] == pytest.approx(100 * 0.5 / 39.9, rel=1e-9)
    # the RPE over 10 m of a constant drift rate: 10 m of travel adds 10/39.9 of the 0.5 m
    assert m["rpe_rmse_m"] == pytest.approx(0.5 * 10.0 / 39.9, rel=0.02)


@pytest.mark.parametrize("delta_m", [1.0, 10.0, 35.0])
def test_ape_and_rpe_are_evo_s_own_numbers(delta_m):
    """vanav computes the APE and RPE on positions itself (evo's pose objects cost more than the
    filter run); evo's metrics classes, run on the same pairs, are the reference."""
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D
    from evo.core.units import Unit

    from vanav.evaluate import _ape_rpe

    rng = np.random.default_rng(4)
    t = np.arange(2000) * 0.05
    p_ref = np.cumsum(rng.normal(0.0, [0.05, 0.05, 0.005], (t.size, 3)) + [0.04, 0.01, 0.0], axis=0)
    p_ref[700:900] = p_ref[699]  # standing still
    p_est = p_ref + np.cumsum(rng.normal(0.0, 0.01, (t.size, 3)), axis=0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1))
    ref = PoseTrajectory3D(positions_xyz=p_ref, orientations_quat_wxyz=q, timestamps=t)
    est = PoseTrajectory3D(positions_xyz=p_est, orientations_quat_wxyz=q, timestamps=t)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=delta_m, delta_unit=Unit.meters, all_pairs=False)
    rpe.process_data((ref, est))
    ours = _ape_rpe(p_est, p_ref, delta_m)
    assert ours[0] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-12)
    assert ours[1] == pytest.approx(rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-12)
    assert len(rpe.error) >= 4


def test_a_position_only_reference_gives_a_3_dof_nees(tmp_path):
    from vanav.streams import Table

    ref = _line()
    tr = _estimate(ref, offset=np.array([0.1, 0.0, 0.0]))
    tr.sigma[:] = 0.1  # 1-sigma 0.1 m, 0.1 rad: the 0.1 m error is one sigma
    pos = Table(("t", "n", "e", "d"), np.column_stack([ref.t, ref[["n", "e", "d"]]]))
    m = vanav.evaluate(tr, pos).metrics
    assert m["nees_dof"] == 3 and m["nees_mean"] == pytest.approx(1.0)
    assert np.isnan(m["yaw_rmse_deg"])


def test_eval_reads_tum_files_in_either_axes(tmp_path, capsys):
    ref = _line()
    tr = _estimate(ref, offset=np.array([0.2, 0.0, 0.0]))
    tr.save(tmp_path / "est")
    ds_dir = tmp_path / "ref"
    ds_dir.mkdir()
    from vanav.io import write_stream
    from vanav.streams import STREAMS

    write_stream(ds_dir / "truth.csv", ref, STREAMS["truth"])
    assert main(["eval", str(tmp_path / "est" / "trajectory.tum"), str(ds_dir)]) == 0
    assert "horizontal position: RMSE 0.200 m" in capsys.readouterr().out
    # the same poses as another tool writes them: ENU positions, FLU body
    tum = np.loadtxt(tmp_path / "est" / "trajectory.tum")
    p_enu = tum[:, [2, 1, 3]] * [1, 1, -1]
    R = _ENU @ quat_to_rot(np.column_stack([tum[:, 7], tum[:, 4:7]])) @ _FLU
    q = rot_to_quat(R)
    np.savetxt(tmp_path / "enu.tum", np.column_stack([tum[:, 0], p_enu, q[:, 1:], q[:, 0]]))
    assert main(["eval", str(tmp_path / "enu.tum"), str(ds_dir), "--frames", "enu", "-o", str(tmp_path / "ev")]) == 0
    out = capsys.readouterr().out
    assert "horizontal position: RMSE 0.200 m" in out and "heading: RMSE 0.000 deg" in out
    assert (tmp_path / "ev" / "eval.png").stat().st_size > 10_000
    assert (tmp_path / "ev" / "eval.csv").read_text().count("\n") == len(ref) + 1


def test_a_saved_trajectory_evaluates_as_the_run_printed(tmp_path):
    ds = vanav.simulate("exp2", seed=2).between(60.0, 70.0)
    tr = vanav.run(ds)
    tr.save(tmp_path / "t")
    back = vanav.load_trajectory(tmp_path / "t")
    a, b = vanav.evaluate(tr, ds.truth), vanav.evaluate(back, ds.truth)
    assert b.metrics["nees_mean"] == pytest.approx(a.metrics["nees_mean"], rel=1e-8)


def test_an_mcap_path_is_the_mcap_file(tmp_path):
    from vanav.io.bag import write_bag

    ds = vanav.simulate("exp2", seed=2).between(60.0, 62.0)
    path = write_bag(ds, tmp_path / "m.mcap", "mcap")
    assert path == tmp_path / "m.mcap" and path.is_file()
    np.testing.assert_allclose(vanav.load(path, suite=ds.suite).imu.data, ds.imu.data, atol=1e-9)


def test_rows_without_an_estimate_are_left_out_of_the_evaluation():
    ref = _line()
    tr = _estimate(ref, offset=np.array([0.1, 0.0, 0.0]))
    tr.sigma[:] = 0.1
    tr.x[100:110] = np.nan  # "invalid" rows, as a run writes them
    tr.mode[:] = "dvl"
    tr.mode[100:110] = "invalid"
    m = vanav.evaluate(tr, ref).metrics
    assert m["samples"] == len(ref) - 10 and m["pos_rmse_m"] == pytest.approx(0.1)
    assert m["nees_mean"] == pytest.approx(1.0)  # one sigma on one position axis, the rest exact
