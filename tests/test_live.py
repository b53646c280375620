"""vanav live: the sensors' own protocols on 127.0.0.1, the live MEKF against the offline replay,
the recording, the ODOMETRY a navigation system receives, and the faults a boat sees.

Every device here is a simulated one playing a simulated mission over loopback; every loop is
bounded in time (the replays run a few times faster than real time)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest

import vanav
from vanav.live.a50 import A50Client, Counts, SimulatedA50, parse_report, report_json
from vanav.live.app import LiveOptions, run_live
from vanav.live.devices import ReplayClock, free_udp_port
from vanav.live.mav import MavlinkImu, OdometryListener, SimulatedImu, imu_from_message

# one worker for all of them: the live view's port, and no second live system competing for the cores
pytestmark = [pytest.mark.filterwarnings("ignore::vanav.DataWarning"), pytest.mark.xdist_group("live")]


@pytest.fixture(scope="module")
def mission():
    """12 s of exp2 with the approach to the tags: DVL throughout, tag poses from about 35 s."""
    return vanav.simulate("exp2", seed=4).between(33.0, 45.0)


# -- the A50 protocol ------------------------------------------------------------------------
def test_a50_velocity_reports_are_parsed_and_bad_lines_counted():
    c = Counts()
    line = report_json(1_700_000_000_123_456, [0.5, -0.1, 0.02], True, 3.2)
    rep = parse_report(line, c)
    assert rep.t_us == 1_700_000_000_123_456 and rep.velocity_valid and rep.altitude == 3.2
    np.testing.assert_array_equal(rep.v, [0.5, -0.1, 0.02])
    assert len(rep.beams) == 4 and rep.covariance.shape == (3, 3)
    obj = json.loads(line)
    obj["new_field_of_a_newer_firmware"] = 1
    assert parse_report(json.dumps(obj), c) is not None and c.unknown_fields == 1
    for bad in ('{"type": "velocity", "vx": 0.1', "not json", "[1, 2]", json.dumps(dict(obj, vx="fast")),
                json.dumps(dict(obj, time_of_validity=1.5))):
        assert parse_report(bad, c) is None
    assert c.malformed == 5
    assert parse_report(json.dumps(dict(obj, vy=float("nan"))).replace("NaN", "NaN"), c) is None and c.nonfinite == 1
    assert parse_report('{"type": "position_local", "x": 1.0}', c) is None and c.ignored == 1
    assert c.reports == 2


def test_the_a50_client_reconnects_after_a_drop_and_survives_garbage(mission):
    d = mission.dvl
    rows = np.column_stack([d.t, d[["vx", "vy", "vz"]], d["valid"], d["altitude"]])
    clock = ReplayClock(rows[0, 0], speed=8.0)
    drop_t = rows[len(rows) // 2, 0]
    srv = SimulatedA50(rows, mission.t0_ns, clock, faults={"drop_at": [drop_t], "garbage_every": 7}).start()
    got = []
    cl = A50Client("127.0.0.1", srv.port, lambda r, a: got.append(r)).start()
    try:
        assert srv.done.wait(10.0)
        time.sleep(0.3)
    finally:
        cl.stop()
        srv.stop()
    assert cl.counts.connects >= 2 and cl.counts.drops >= 1  # dropped and back
    assert cl.counts.malformed >= len(got) // 7 - 1
    t_us = np.array([r.t_us for r in got])
    expect = (mission.t0_ns + np.round(rows[:, 0] * 1e9).astype(np.int64)) // 1000
    assert set(t_us) <= set(expect) and len(got) >= len(rows) - 25  # what the drop cost, nothing else
    i = np.searchsorted(expect, t_us)
    np.testing.assert_allclose(np.array([r.v for r in got]), rows[i, 1:4], rtol=0, atol=1e-15)


# -- MAVLink ---------------------------------------------------------------------------------
def test_mavlink_imu_messages_in_si_units():
    from pymavlink.dialects.v20 import common as m

    hi = m.MAVLink_highres_imu_message(123, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    t, f, w = imu_from_message(hi)
    assert t == 123 and np.allclose(f, [0.1, 0.2, -9.8], atol=1e-6) and np.allclose(w, [0.01, 0.02, 0.03], atol=1e-8)
    sc = m.MAVLink_scaled_imu_message(5, 10, -20, -1000, 5, -6, 7, 0, 0, 0, 0)  # mG, mrad/s
    t, f, w = imu_from_message(sc)
    assert t == 5000 and np.allclose(f, [0.0980665, -0.196133, -9.80665]) and np.allclose(w, [0.005, -0.006, 0.007])
    assert imu_from_message(m.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3)) is None


def test_odometry_frames_are_pymavlinks_byte_for_byte():
    """vanav packs ODOMETRY itself (one compiled call: the live path's least work); pymavlink's
    packing of the same fields -- covariances as vanav.io.bagwrite rotates them for ROS -- is the
    reference, over random states, a zero covariance (payload truncation) and every reset count."""
    from pymavlink.dialects.v20 import common as m

    from vanav.geometry import quat_to_rot
    from vanav.io.bagwrite import ros_covariances
    from vanav.live.mav import OdometrySender

    rng = np.random.default_rng(3)
    sender = OdometrySender("udpout:127.0.0.1:9")  # never sent: frames only
    iu = np.triu_indices(6)
    pa = [0, 1, 2, 9, 10, 11]
    for k in range(40):
        x = rng.normal(size=16)
        x[9:13] /= np.linalg.norm(x[9:13])
        A = rng.normal(size=(15, 15))
        P = A @ A.T if k % 10 else np.zeros((15, 15))
        w = rng.normal(size=3)
        ref_mav = m.MAVLink(None, srcSystem=1, srcComponent=197)
        ref_mav.seq = sender.seq
        got = bytes(sender.frame(10**12 + k, x, P, w, 0.02, 250 + k))
        R = quat_to_rot(x[9:13])
        Cp, Ct = ros_covariances(R[None], P[np.ix_(pa, pa)][None], P[None, 3:6, 3:6])
        Ct = Ct[0]
        Ct[3:, 3:] = 0.02 * np.eye(3)
        ref = m.MAVLink_odometry_message(10**12 + k, 1, 12, *x[0:3], x[9:13].tolist(), *(R.T @ x[3:6]), *(w - x[13:16]),
                                         Cp[0][iu].tolist(), Ct[iu].tolist(), (250 + k) % 256, 3, 100).pack(ref_mav)
        assert got == bytes(ref), k
    x[0] = 1e39  # beyond float32: an error the runtime counts, not a frame
    with pytest.raises(ValueError, match="float32"):
        sender.frame(0, x, P, w, 0.02, 0)
    sender.close()


def test_recorded_messages_are_the_type_stores_byte_for_byte():
    """The recording serialises the IMU and the estimate itself (they come at the IMU and output
    rates); rosbags' type store serialising the same messages is the reference: frame names of
    every length (CDR's alignment), random states."""
    from vanav.geometry import quat_to_rot
    from vanav.io.rostypes import typestore
    from vanav.live.runtime import _header, _ros_covariances, _vec, imu_cdr, odometry_cdr

    st = typestore(2)
    T = st.types
    rng = np.random.default_rng(5)
    for k in range(12):
        ns = 1_700_000_000_123_456_789 + 7919 * k
        frame, child = "n" * (k + 1), "c" * (2 * k + 1)
        x = rng.normal(size=16)
        x[9:13] /= np.linalg.norm(x[9:13])
        A = rng.normal(size=(15, 15))
        P = A @ A.T
        R = quat_to_rot(x[9:13])
        Cp, Ct = _ros_covariances(R, P)
        Ct[3:, 3:] = -np.eye(3)  # the rate: not estimated
        vals = np.empty(85)
        odometry_cdr(ns, frame, child, x, P, out=vals)
        # the compiled covariances are the numpy ones to rounding (summation order: a BLAS's own) ...
        np.testing.assert_allclose(vals[7:43], Cp.reshape(36), rtol=1e-12, atol=1e-12 * np.abs(Cp).max())
        np.testing.assert_allclose(vals[49:85], Ct.reshape(36), rtol=1e-12, atol=1e-12 * np.abs(Ct).max())
        Cp, Ct = vals[7:43].reshape(6, 6), vals[49:85].reshape(6, 6)  # ... and serialised as rosbags does
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x[0], y=x[1], z=x[2]),
                                           orientation=T["geometry_msgs/msg/Quaternion"](w=x[9], x=x[10], y=x[11], z=x[12]))
        np.testing.assert_allclose(vals[43:46], R.T @ x[3:6], rtol=1e-12, atol=1e-12 * np.abs(x[3:6]).max())
        twist = T["geometry_msgs/msg/Twist"](linear=_vec(vals[43:46]), angular=_vec([0.0, 0.0, 0.0]))
        odo = T["nav_msgs/msg/Odometry"](
            header=_header(ns, frame), child_frame_id=child,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=Cp.reshape(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=Ct.reshape(36)))
        assert odometry_cdr(ns, frame, child, x, P) == bytes(st.serialize_cdr(odo, "nav_msgs/msg/Odometry")), k
        f, w = rng.normal(size=3), rng.normal(size=3)
        cov = np.zeros(9)
        imu = T["sensor_msgs/msg/Imu"](header=_header(ns, frame),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                                       orientation_covariance=np.r_[-1.0, np.zeros(8)], angular_velocity=_vec(w),
                                       angular_velocity_covariance=cov, linear_acceleration=_vec(f),
                                       linear_acceleration_covariance=cov)
        assert imu_cdr(ns, frame, f, w) == bytes(st.serialize_cdr(imu, "sensor_msgs/msg/Imu")), k


def test_imu_samples_over_mavlink_arrive_as_float32_of_the_mission(mission):
    rows = mission.imu.data[:500]
    port = free_udp_port()
    got = []
    src = MavlinkImu(f"udpin:127.0.0.1:{port}", lambda t, f, w, a: got.append((t, f, w))).start()
    sim = SimulatedImu(rows, mission.t0_ns, ReplayClock(rows[0, 0], speed=5.0), port, faults={"garbage_every": 50})
    try:
        sim.start()
        assert sim.done.wait(10.0)
        time.sleep(0.3)
    finally:
        sim.stop()
        src.stop()
    assert len(got) == len(rows) and src.counts["bad"] >= 5
    f = np.array([g[1] for g in got])
    np.testing.assert_array_equal(f, rows[:, 1:4].astype(np.float32).astype(float))
    t = np.array([g[0] for g in got])
    np.testing.assert_array_equal(t, (mission.t0_ns + np.round(rows[:, 0] * 1e9).astype(np.int64)) // 1000)


# -- the live system -------------------------------------------------------------------------
def _live(mission, tmp_path, speed=3.0, faults=None, name="rec.mcap"):
    listener = OdometryListener().start()
    try:
        rt = run_live(LiveOptions(suite=mission.suite, replay=mission, speed=speed, record=str(tmp_path / name),
                                  mavlink_out=f"udpout:127.0.0.1:{listener.port}", status=False, faults=faults,
                                  keep_trajectory=True))
        time.sleep(0.3)
    finally:
        listener.stop()
    return rt, listener.messages


@pytest.fixture(scope="module")
def live_run(mission, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    rt, odo = _live(mission, tmp)
    return rt, odo, tmp / "rec.mcap"


def test_live_estimate_is_the_offline_one_within_a_centimetre(mission, live_run):
    rt, _, _ = live_run
    tr = rt.trajectory()
    off = vanav.run(mission)
    t = tr.t + (tr.t0_ns - mission.t0_ns) * 1e-9  # the live clock starts at the first IMU sample
    k = np.searchsorted(off.t, t - 1e-6)
    assert np.max(np.abs(off.t[k] - t)) < 1e-6 and len(tr) >= len(off) - 2
    # MAVLink carries float32 samples and microsecond stamps: the only difference from offline
    assert np.max(np.linalg.norm(off.p[k] - tr.p, axis=1)) < 0.01
    assert rt.rt.dropped_late == 0 and rt.health.sources["dvl"]["messages"] == len(mission.dvl)


def test_the_recording_replays_to_the_live_trajectory(live_run):
    rt, _, rec = live_run
    assert rec.is_file() and not rec.with_name(rec.name + ".part").exists()
    ds = vanav.load(rec)  # with the rec.mcap.suite.toml beside it
    off = vanav.run(ds)
    tr = rt.trajectory()
    k = np.searchsorted(off.t, tr.t - 1e-9)
    assert np.max(np.abs(off.t[k] - tr.t)) < 1e-9
    np.testing.assert_allclose(off.x[k], tr.x, rtol=0, atol=1e-9)
    assert ds.recording is not None and {t for t, *_ in ds.recording.topics} >= {
        "/adis_imu", "/dvl/data", "/apriltag_bundle_pose", "/vanav/mekf/odometry", "/vanav/health"}
    # the integrity of the estimate at the last status: the offline run's at that time, as it was then
    hpl, trust, alert = rt.integrity_now
    k = int(np.searchsorted(off.t, rt.integrity_t - 1e-9))
    assert hpl == pytest.approx(off.hpl95[k], rel=0.05) and not alert
    integ = rt._health_json()["integrity"]
    assert integ["limit_m"] == 1.0 and integ["hpl95_m"] == hpl and (integ["trust_s"] is None or integ["trust_s"] > 0)


def test_odometry_reaches_the_navigation_system(live_run):
    rt, odo, _ = live_run
    assert len(odo) > 100
    tr = rt.trajectory()
    t_us = (tr.t0_ns // 1000) + np.round(tr.t * 1e6).astype(np.int64)
    hits = 0
    for _, m in odo[::25]:
        assert (m.frame_id, m.child_frame_id, m.estimator_type) == (1, 12, 3)
        j = int(np.searchsorted(t_us, m.time_usec))
        if j < len(t_us) and t_us[j] == m.time_usec:
            hits += 1
            # the estimate as it was at the sample's arrival: the final one moved by the late tag poses since
            np.testing.assert_allclose([m.x, m.y, m.z], tr.p[j], atol=0.03)
            assert abs(abs(np.dot(m.q, tr.q[j])) - 1.0) < 1e-5
            assert m.pose_covariance[0] > 0 and m.velocity_covariance[0] > 0
    assert hits > 3
    rate = len(odo) / (tr.t[-1] - tr.t[0])
    assert 40.0 < rate < 55.0  # [live] output_rate_hz = 50


def test_the_integrity_reaches_the_navigation_system_as_named_values(mission, tmp_path):
    """hpl95_m, trust_s and the alert as NAMED_VALUE_FLOAT at the status rate, beside ODOMETRY."""
    listener = OdometryListener().start()
    try:
        rt = run_live(LiveOptions(suite=mission.suite, replay=mission.between(33.0, 38.0), speed=3.0,
                                  mavlink_out=f"udpout:127.0.0.1:{listener.port}", status=False))
        time.sleep(0.3)
    finally:
        listener.stop()
    got = {}
    for _, m in listener.named:
        got.setdefault(m.name, []).append(m.value)
    assert {"hpl95_m", "trust_s", "alert"} <= set(got) and len(got["hpl95_m"]) >= 1
    assert all(0.0 < v < 1.0 for v in got["hpl95_m"]) and set(got["alert"]) <= {0.0, 1.0}
    assert got["hpl95_m"][-1] == pytest.approx(rt.integrity_now[0], rel=1e-6)


@pytest.mark.slow
def test_faults_are_survived_counted_and_nothing_is_lost(mission, tmp_path):
    d0 = float(mission.dvl.t[len(mission.dvl) // 2])
    faults = {"dvl": {"drop_at": [d0], "garbage_every": 9, "clock_jump": (43.5, 2.0)},
              "imu": {"garbage_every": 200, "gap": (40.0, 40.9)}, "camera": {"stall": (38.0, 44.5)}}
    rt, _ = _live(mission, tmp_path, speed=3.0, faults=faults)
    c = rt.source_counts
    h = rt.health.sources
    assert h["dvl"]["clock"] >= 10  # the DVL's clock jumped 2 s: counted, not fused
    assert h["camera"].get("stale_events", 0) >= 1  # the camera stalled 6.5 s, longer than its 5-s timeout: stale
    assert c["dvl"]["drops"] >= 1 and c["dvl"]["connects"] >= 2 and c["dvl"]["malformed"] > 5
    assert c["imu"]["bad"] > 5
    tr = rt.trajectory()
    assert np.all(np.isfinite(tr.x)) and tr.t[-1] > mission.duration - 0.5
    gap = np.diff(tr.t).max()
    assert 0.85 < gap < 0.95 and rt.gaps == 0  # the 0.9-s IMU gap, bridged (up to [imu] max_gap_s)
    off = vanav.run(mission)
    t = tr.t + (tr.t0_ns - mission.t0_ns) * 1e-9
    k = np.searchsorted(off.t, t - 1e-6)
    assert np.max(np.linalg.norm(off.p[k] - tr.p, axis=1)) < 0.5  # the lost data costs accuracy, not the estimate
    ds = vanav.load(tmp_path / "rec.mcap")  # the recording is complete and reads back
    assert len(ds.imu) == len(tr) + 1


def test_vanav_live_replay_from_the_command_line_stops_on_sigint(tmp_path):
    mission = vanav.simulate("exp2", seed=4).between(33.0, 60.0)
    mission.save(tmp_path / "m")
    rec = tmp_path / "r.mcap"
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.Popen([sys.executable, "-m", "vanav.cli", "live", "--replay", str(tmp_path / "m"), "--speed", "2",
                             "--record", str(rec)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    lines: list = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 90.0  # the start (workers, compiled kernels) takes longer on a loaded machine
    while time.monotonic() < deadline and not any(ln.startswith("vanav live: t ") for ln in lines[:]):
        time.sleep(0.2)
    time.sleep(2.0)  # a little of the mission, then the signal
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)
    reader.join(timeout=10)
    err = "".join(lines)
    assert proc.returncode == 0, err
    assert "vanav live: replaying exp2" in err and "vanav live: health:" in err and f"wrote {rec}" in err
    assert "vanav live: t " in err  # the status line
    ds = vanav.load(rec)
    assert 3.0 < ds.duration < 26.0  # stopped part-way, the recording closed and whole


# -- the operator's view and the camera ------------------------------------------------------
class _WsClient:
    """A minimal WebSocket client (RFC 6455), enough to speak to the Foxglove server."""

    def __init__(self, host, port, timeout=5.0):
        import base64
        import socket

        self.s = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.s.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                        "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            buf += self.s.recv(4096)
        head, self.rest = buf.split(b"\r\n\r\n", 1)
        self.status = head.split(b"\r\n")[0].decode()

    def _read(self, n):
        while len(self.rest) < n:
            d = self.s.recv(65536)
            if not d:
                raise EOFError
            self.rest += d
        out, self.rest = self.rest[:n], self.rest[n:]
        return out

    def recv(self):
        import struct

        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._read(8))[0]
        return b0 & 0x0F, self._read(n)

    def send_text(self, text):
        import struct

        data, mask = text.encode(), os.urandom(4)
        n = len(data)
        head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n))
        self.s.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def test_the_live_view_serves_foxglove_the_estimate(mission):
    import socket
    import threading

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ds = mission.between(33.0, 38.0)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("rt", run_live(LiveOptions(
        suite=ds.suite, replay=ds, speed=2.0, status=False, foxglove=f"127.0.0.1:{port}"))))
    th.start()
    try:
        deadline = time.monotonic() + 10.0
        while True:
            try:
                c = _WsClient("127.0.0.1", port)
                break
            except OSError:
                assert time.monotonic() < deadline
                time.sleep(0.2)
        assert c.status.startswith("HTTP/1.1 101")
        channels, got = {}, 0
        while got < 5 and time.monotonic() < deadline:
            op, data = c.recv()
            if op == 1:
                m = json.loads(data)
                if m.get("op") == "advertise":
                    channels.update({ch["topic"]: ch for ch in m["channels"]})
                    if "/vanav/mekf/pose" in channels and got == 0:
                        c.send_text(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": 7, "channelId": channels["/vanav/mekf/pose"]["id"]}]}))
            elif op == 2 and data[0] == 1:  # message data of our subscription
                assert int.from_bytes(data[1:5], "little") == 7
                got += 1
    finally:
        th.join(timeout=30)
    assert got == 5
    assert channels["/vanav/mekf/pose"]["schemaName"] == "foxglove.PoseInFrame"
    assert {"/vanav/mekf/track", "/vanav/mekf/uncertainty", "/vanav/health", "/vanav/tags"} <= set(channels)


def test_the_camera_worker_gives_what_vanav_detect_gives(tmp_path):
    import shutil

    from vanav.live.camera import CameraWorker
    from vanav.sim.render import render_mission
    from vanav.vision.frontend import detect_poses, image_source

    ds = vanav.simulate("exp2", seed=0)
    render_mission("exp2", ds.suite, tmp_path / "src", 60.0, 60.4, seed=0)
    rows = [ln.split(",") for ln in (tmp_path / "src" / "index.csv").read_text().splitlines()[1:]]
    watch = tmp_path / "watch"
    watch.mkdir()
    got = []
    w = CameraWorker(str(watch), ds.suite, lambda s, r, a: got.append((s, r))).start()
    try:
        for t, f in rows:  # frames appear one by one, named by their epoch nanoseconds, as a driver writes them
            shutil.copy(tmp_path / "src" / f, watch / f"frame_{ds.t0_ns + int(round(float(t) * 1e9))}.png")
            time.sleep(0.05)
        deadline = time.monotonic() + 30.0
        while len(got) < len(rows) and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        w.stop()
    ref, _ = detect_poses(image_source(tmp_path / "src"), ds.suite)
    assert len(got) == len(ref) == len(rows) > 3
    from vanav.models.tags import fixed_rows

    np.testing.assert_array_equal(np.array([r for _, r in got]), fixed_rows(ref)[:, 1:])  # bundle, camera 0 appended
    np.testing.assert_allclose([(s - ds.t0_ns) * 1e-9 for s, _ in got], ref.t, atol=1e-6)


@pytest.mark.slow
def test_a_recording_killed_mid_write_reads_back_to_its_last_chunk(tmp_path):
    # long enough that the kill, once a chunk is on disk, comes well before the recording closes
    mission = vanav.simulate("exp2", seed=4).between(0.0, 150.0)
    mission.save(tmp_path / "m")
    rec = tmp_path / "r.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "vanav.cli", "live", "--replay", str(tmp_path / "m"), "--speed", "3",
                             "--record", str(rec), "--foxglove", "off", "-q"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=dict(os.environ, PYTHONWARNINGS="ignore"))
    part = tmp_path / "r.mcap.part"
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:  # until at least one chunk (1 MiB) is on disk
        files = list(part.glob("*.mcap")) if part.exists() else []
        if files and files[0].stat().st_size > 1_200_000:
            break
        time.sleep(0.2)
    assert proc.poll() is None  # still recording
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert not rec.exists()  # nothing that looks complete
    with pytest.raises(vanav.InputError, match=r"an interrupted vanav live recording; read what it holds with: vanav run"):
        vanav.load(part)
    with pytest.warns(vanav.DataWarning, match="truncated or damaged bag"):
        ds = vanav.load(next(part.glob("*.mcap")), suite=mission.suite)
    assert ds.duration > 2.0 and len(ds.imu) > 500
    np.testing.assert_allclose(ds.imu[["ax", "ay", "az"]][:100],
                               mission.imu[["ax", "ay", "az"]][:100].astype(np.float32).astype(float), atol=0)


def test_hostile_inputs_are_counted_and_never_hang_or_kill_a_source(mission):
    from vanav.live.app import _replay_suite
    from vanav.live.runtime import LiveRuntime

    suite, _, start = _replay_suite(mission)
    rt = LiveRuntime(suite, start_us=start)
    rows = mission.imu.data[:600]
    t_us = (mission.t0_ns + np.round(rows[:, 0] * 1e9).astype(np.int64)) // 1000
    t_us[300:] += 10**15  # a clock jump of 31 years: restarted after, not bridged in sub-steps
    rows = rows.copy()
    rows[100, 1] = 1e30  # beyond the sensor's range: dropped, as offline
    t0 = time.monotonic()
    for tu, row in zip(t_us, rows):
        rt.imu(int(tu), row[1:4], row[4:7], time.monotonic())
    assert time.monotonic() - t0 < 5.0
    assert rt.gaps == 1 and rt.health.sources["imu"]["rejected"] == 1 and rt.rt is not None
    assert np.all(np.isfinite(rt.rt.mekf.x))
    c = Counts()
    for bad in ("[" * 100000 + "]" * 100000, json.dumps(json.loads(report_json(10**30, [0, 0, 0], True, 1.0))),
                report_json(-5, [0, 0, 0], True, 1.0)):
        assert parse_report(bad, c) is None
    assert c.malformed == 3


def test_measurements_that_come_before_the_imu_are_used_as_offline(mission):
    """A DVL report or a bundle pose that arrives before the IMU sample it follows (the IMU's
    first packets late, a slow start) is the filter's all the same, as offline: delivered before
    any IMU sample, the final estimate is, to rounding, that of the same messages in time order."""
    from vanav.live.app import _replay_suite
    from vanav.live.runtime import LiveRuntime

    suite, _, start = _replay_suite(mission)
    imu, dvl, tp = mission.imu.data[:1000], mission.dvl.data, mission.tag_pose.data
    us = lambda t: (mission.t0_ns + int(round(t * 1e9))) // 1000  # noqa: E731
    cols = [mission.dvl.columns.index(c) for c in ("vx", "vy", "vz", "valid", "altitude")]
    reports = [(r[0], parse_report(report_json(us(r[0]), r[cols[:3]], bool(r[cols[3]]), r[cols[4]]), Counts()))
               for r in dvl if r[0] <= imu[-1, 0]]
    poses = [(r[0], r[1:]) for r in tp if r[0] <= imu[-1, 0]]

    def feed(early_s):
        """Every measurement before the IMU sample after it; those of the first ``early_s`` before any."""
        rt = LiveRuntime(suite, start_us=start, keep_trajectory=True)
        queue = sorted([(t, 0, r) for t, r in reports] + [(t, 1, r) for t, r in poses], key=lambda e: e[:2])
        hand = lambda t, kind, r: rt.dvl(r, time.monotonic()) if kind == 0 else rt.pose(  # noqa: E731
            mission.t0_ns + int(round(t * 1e9)), r, time.monotonic())
        while queue and queue[0][0] < imu[0, 0] + early_s:
            hand(*queue.pop(0))
        for row in imu:
            while queue and queue[0][0] <= row[0]:
                hand(*queue.pop(0))
            rt.imu(us(row[0]), row[1:4], row[4:7], time.monotonic())
        rt.close()
        return rt

    in_order, early = feed(0.0), feed(0.4)
    n_early = sum(t < imu[0, 0] + 0.4 for t, _ in reports)
    assert n_early >= 3 and early.health.sources["dvl"]["messages"] == len(reports)
    assert sum(early.health.sources[s]["clock"] + early.health.sources[s]["late"] for s in ("dvl", "camera")) == 0
    a, b = in_order.trajectory(), early.trajectory()
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-9)
    assert len(early.rt.mekf.nis) == len(in_order.rt.mekf.nis) > n_early


def test_a_dvl_that_never_answers_is_stale(mission):
    from vanav.live.app import _replay_suite
    from vanav.live.runtime import LiveRuntime

    suite, _, _ = _replay_suite(mission)
    rt = LiveRuntime(suite)
    rt.expect("dvl")
    rt._check_health(time.monotonic() + 2.5)  # past the DVL's 2-s timeout with nothing from it
    assert rt.health.sources["dvl"]["stale"] and not rt.health.sources["camera"]["stale"]


def test_live_starts_from_the_first_accepted_tag_pose_as_offline():
    import dataclasses

    from vanav.live.runtime import LiveRuntime
    from vanav.measurements import initial_state, tag_model
    from vanav.models import ImuModel

    ds = vanav.simulate("exp2", seed=4).between(60.0, 63.0)
    init = dataclasses.replace(ds.suite.initial_state, t_s=None, p_n_m=None, v_n_m_s=None, rpy_deg=None, b_acc=None,
                               b_gyro=None)
    suite = ds.suite.replace(initial_state=init)
    rt = LiveRuntime(suite)
    tp, j = ds.tag_pose.data, 0
    for row in ds.imu.data:  # each pose handed over before the IMU sample after it, as it would arrive
        while j < len(tp) and tp[j, 0] <= row[0]:
            rt.pose(ds.t0_ns + int(round(tp[j, 0] * 1e9)), tp[j, 1:], 0.0)
            j += 1
        rt.imu((ds.t0_ns + int(round(row[0] * 1e9))) // 1000, row[1:4], row[4:7], 0.0)
    f_b, _ = ImuModel.from_config(suite.imu).to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    k0, x0, source = initial_state(dataclasses.replace(ds, truth=None, suite=suite), tag_model(ds), f_b)
    assert rt.init_source == source == "tag"
    np.testing.assert_array_equal(rt.x0, x0)


def test_the_fixed_lag_smoother_runs_alongside_as_offline(mission, tmp_path):
    """``--backends mekf,fixed-lag``: the smoother in its own process, fed what the MEKF is fed; its
    keyframes recorded beside the MEKF's, where the offline smoother puts them (MAVLink's float32
    samples the only difference), none skipped at this speed. Fed the MEKF's aids, it takes the
    bundle poses (not the corners the offline smoother prefers where a mission has them)."""
    from pathlib import Path

    from vanav.graph import GraphConfig

    from rosbags.highlevel import AnyReader

    rec = tmp_path / "fl.mcap"
    rt = run_live(LiveOptions(suite=mission.suite, replay=mission, speed=3.0, record=str(rec), status=False,
                              backends=("mekf", "fixed-lag"), keep_trajectory=True))
    h = rt.alongside.health
    assert rt.alongside.error is None and h["keyframes_skipped"] == 0 and h["starts"] == 1
    rows = []
    with AnyReader([Path(rec)]) as r:
        conns = [c for c in r.connections if c.topic == "/vanav/fixed_lag/odometry"]
        for c, _, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            p = m.pose.pose.position
            rows.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, p.x, p.y, p.z, m.pose.covariance[0]))
    a = np.array(rows, dtype=float)
    off = vanav.run(mission, backend="fixed-lag", config=GraphConfig.from_suite(mission.suite, tag_factor="bundle-pose"))
    t = (a[:, 0] - mission.t0_ns) * 1e-9
    k = np.searchsorted(off.t, t - 1e-6)
    assert len(a) >= 10 * mission.duration - 25 and np.max(np.abs(off.t[k] - t)) < 1e-5
    assert np.max(np.linalg.norm(off.p[k] - a[:, 1:4], axis=1)) < 0.01
    assert np.all(a[:, 4] > 0)
    # the MEKF unaffected: its estimate is the offline one, as without the smoother
    tr = rt.trajectory()
    offm = vanav.run(mission)
    j = np.searchsorted(offm.t, tr.t + (tr.t0_ns - mission.t0_ns) * 1e-9 - 1e-6)
    assert np.max(np.linalg.norm(offm.p[j] - tr.p, axis=1)) < 0.01


@pytest.mark.slow
def test_a_killed_runtime_leaves_no_worker_behind(tmp_path):
    """SIGKILL (no handler runs, no atexit): the replay devices and the smoother alongside see their
    parent gone and end by themselves."""
    proc = subprocess.Popen([sys.executable, "-m", "vanav", "live", "--replay", "exp2", "--backends", "mekf,fixed-lag",
                             "--foxglove", "off", "-q", "--duration", "60"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    kids = []
    deadline = time.monotonic() + 60.0
    while len(kids) < 2 and time.monotonic() < deadline:  # the devices and the smoother are up
        time.sleep(0.5)
        kids = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    assert len(kids) >= 2
    proc.kill()
    proc.wait(timeout=10)

    def alive(pid):
        try:
            with open(f"/proc/{pid}/stat") as fh:
                return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 10.0
    while any(alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(k) for k in kids)


@pytest.mark.parametrize("argv,why", [
    (["--speed", "1e-300"], "from 0.01 to 1000"), (["--speed", "inf"], "from 0.01 to 1000"),
    (["--backends", "mekf,,"], "--backends"), (["--backends", "mekf,fixed-lag,fixed-lag"], "--backends"),
    (["--backends", "fixed-lag"], "--backends"),
])
def test_live_options_out_of_range_are_one_line_before_any_work(argv, why, capsys):
    from vanav.cli import main

    assert main(["live", "--replay", "exp2", "--foxglove", "off", "-q", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0] and "replaying" not in err[0]


def test_a_signal_to_the_whole_process_group_stops_live_cleanly(tmp_path):
    """systemd's stop, ``timeout`` and ``kill -TERM -PGID`` signal every process of the group: the
    workers ignore it (the runtime stops them), the runtime closes the recording and exits 0. A
    worker killed by it used to leave the runtime blocked for ever in an event's set()."""
    rec = tmp_path / "g.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "vanav", "live", "--replay", "exp2", "--speed", "2", "--foxglove",
                             "off", "-q", "--backends", "mekf,fixed-lag", "--record", str(rec)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 60.0
    while not rec.with_name(rec.name + ".part").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=30)
    finally:  # a hung run must not outlive the test
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == 0, err
    assert rec.is_file() and "health" in err and "Traceback" not in err


def test_a_partial_lock_is_used_live_as_offline(tmp_path):
    """The A50 reports the beams of a ping some lost; the live MEKF uses them as vanav run does."""
    mission = vanav.simulate("exp1-partial-lock", seed=1).between(20.0, 30.0)
    partial = int(np.sum((mission.dvl["valid"] == 0) & (mission.dvl[[f"beam{k}_valid" for k in range(4)]].sum(axis=1) > 0)))
    assert partial > 20
    rt, _ = _live(mission, tmp_path, speed=3.0)
    assert rt.health.sources["dvl"]["rejected"] == 0 and rt.rt.dropped_late == 0
    tr, off = rt.trajectory(), vanav.run(mission)
    t = tr.t + (tr.t0_ns - mission.t0_ns) * 1e-9
    k = np.searchsorted(off.t, t - 1e-6)
    assert np.max(np.linalg.norm(off.p[k] - tr.p, axis=1)) < 0.01
