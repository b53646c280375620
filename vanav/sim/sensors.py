"""Sensor simulation with the paper's hardware (the authors' recorded system), from a truth trajectory.

* IMU (ADIS16490, 250 Hz): white noise of the suite's densities, first-order Gauss-Markov
  biases (eqs. (15), (17)) driven by the ``*_random_walk`` densities, timestamp jitter, the
  IMU-to-body mounting rotation of the suite.
* DVL (Waterlinked A50 at the bow): the velocity of its own point (lever arm), a ping rate of
  4-15 Hz that falls with altitude over a rocky sea floor, a constant scale-factor error and
  misalignment (a calibrated but imperfect sensor), white noise, and bottom-lock loss
  in bursts (a two-state Markov chain whose rate follows the scenario's schedule), below the
  minimum altitude, above 3.75 m/s and at steep pitch. Each of the four beams is traced to the
  floor (:func:`beam_geometry`): a beam that meets the quay's wall first, or the floor at a
  grazing angle (a steep flank), loses lock alone, and its ping is partial.
* Camera tag-bundle poses (ZED 2i left camera, 15 Hz): tags count only inside the horizontal
  and vertical field of view, facing the camera, with a detection probability that falls off
  around 24 m; noise from a pinhole error model that grows with distance (lateral ~ d,
  depth ~ d^2 / bundle width), with the honest 6x6 covariance written beside each pose;
  occasional frames with a single tag; dropped frames.
* RTK INS reference (SBG Ellipse 2D, 50 Hz, 5.6 cm) and standalone GNSS fixes (1 Hz, 1.5 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vanav.earth import ned_to_llh
from vanav.geometry import euler_to_rot, quat_to_euler, rot_to_quat, so3_exp
from vanav.streams import REFERENCE_SIGMA_COLUMNS, STREAMS, TAG_CORNER_COLUMNS, TAG_COV_COLUMNS, Table
from vanav.models import DvlModel, ImuModel, TagSite, gauss_markov_step
from vanav.sim.scenarios import FACING, Scenario
from vanav.sim.trajectory import HarborTrajectory
from vanav.suite import InitialStateConfig, Suite

__all__ = ["SensorSettings", "simulate_imu", "simulate_dvl", "simulate_tags", "simulate_rtk", "simulate_gnss", "seafloor_depth"]


@dataclass(frozen=True)
class SensorSettings:
    """Simulation knobs that are not part of the sensor suite."""

    imu_jitter_s: float = 20e-6
    accel_bias0_sigma: float = 3e-3  # m/s^2, turn-on bias after calibration
    gyro_bias0_sigma: float = 1e-4  # rad/s
    dvl_jitter_s: float = 3e-3
    dvl_white_sigma_m_s: float = 0.01  # white velocity noise per ping
    dvl_scale_sigma: float = 0.003  # per-axis scale-factor error, constant over a mission (A50: +-1.01 %)
    dvl_misalignment_sigma_rad: float = math.radians(0.1)  # residual mounting misalignment
    dvl_invalid_noise_m_s: float = 0.5  # what an unlocked A50 reports: garbage about the truth
    dvl_max_pitch_rad: float = math.radians(20.0)
    dvl_clock_offset_s: float = 0.0  # the DVL's stamps late against the IMU clock by this (a constant)
    cam_clock_offset_s: float | tuple = 0.0  # the camera's, likewise (a tuple: each camera's, in the suite's order)
    cam_jitter_s: float = 2e-3
    cam_frame_drop: float = 0.05
    tag_miss: float = 0.03  # per-tag miss probability inside range (gives single-tag frames)
    tag_range_50_m: float = 24.0  # detection probability 1/2 at this distance
    tag_range_width_m: float = 1.5
    tag_max_view_angle_rad: float = math.radians(70.0)
    pixel_sigma: float = 0.5
    rtk_rate_hz: float = 50.0
    rtk_sigma_h_m: float = 0.056 / math.sqrt(2.0)  # 5.6 cm horizontal
    rtk_sigma_v_m: float = 0.1
    rtk_sigma_vel_m_s: float = 0.03
    rtk_sigma_att_rad: tuple = (math.radians(0.05), math.radians(0.05), math.radians(0.2))
    gnss_rate_hz: float = 1.0
    gnss_sigma_m: float = 1.5

    def camera_clock_offset(self, camera: int) -> float:
        """How late camera number ``camera``'s stamps are (``cam_clock_offset_s``: one for every
        camera, or a tuple of each camera's; a camera beyond the tuple: 0)."""
        off = self.cam_clock_offset_s
        if isinstance(off, (tuple, list)):
            return float(off[camera]) if camera < len(off) else 0.0
        return float(off)


def _dock_x(p: np.ndarray) -> np.ndarray:
    """Distance along the quay normal (negative on the water side)."""
    return p[..., 0] * math.cos(FACING) + p[..., 1] * math.sin(FACING)


#: a rock shoal off the quay (dock frame: metres out, metres along; height, radius [m]) whose
#: flanks, up to 39 deg, are steep enough to lose single DVL beams (:func:`beam_geometry`)
SHOAL = (-25.0, -45.0, 4.0, 3.0)


def _dock_y(p: np.ndarray) -> np.ndarray:
    """Distance along the quay."""
    return -p[..., 0] * math.sin(FACING) + p[..., 1] * math.cos(FACING)


def seafloor_depth(p: np.ndarray) -> np.ndarray:
    """Depth [m] of the rocky harbor floor below the surface at NED position(s) ``p``."""
    out = _dock_x(p)
    n, e = p[..., 0], p[..., 1]
    slope = 1.2 + 6.8 * (1.0 - np.exp(np.minimum(out, 0.0) / 15.0))
    rocks = 0.35 * np.sin(0.31 * n + 1.0) * np.sin(0.23 * e + 0.4) + 0.15 * np.sin(1.3 * n - 0.7 * e)
    sx, sy, height, radius = SHOAL
    d2 = ((out - sx) ** 2 + (_dock_y(p) - sy) ** 2) / radius**2
    return slope + rocks - height * np.exp(-0.5 * np.minimum(d2, 1e4))


def simulate_imu(traj: HarborTrajectory, suite: Suite, duration: float, rng: np.random.Generator, st: SensorSettings):
    """IMU samples in the IMU frame and the true body-frame biases at each sample."""
    cfg = suite.imu
    model = ImuModel.from_config(cfg)
    h = 1.0 / cfg.rate_hz
    n = int(math.floor(duration * cfg.rate_hz)) + 1
    t = np.arange(n) * h + np.clip(rng.normal(0.0, st.imu_jitter_s, n), -0.2 * h, 0.2 * h)
    t[0] = 0.0
    truth = traj.sample(t)
    dt = np.diff(t, prepend=t[0] - h)
    b_acc = np.empty((n, 3))
    b_gyr = np.empty((n, 3))
    b_acc[0] = rng.normal(0.0, st.accel_bias0_sigma, 3)
    b_gyr[0] = rng.normal(0.0, st.gyro_bias0_sigma, 3)
    e_acc = rng.standard_normal((n, 3))
    e_gyr = rng.standard_normal((n, 3))
    steps = [(gauss_markov_step(cfg.t_acc_s, cfg.accel_random_walk, h_k), gauss_markov_step(cfg.t_gyro_s, cfg.gyro_random_walk, h_k))
             for h_k in dt.tolist()]
    (pa, sa), (pg, sg) = (np.array(v).T for v in zip(*steps))
    w_acc, w_gyr = (sa[:, None] * e_acc).tolist(), (sg[:, None] * e_gyr).tolist()
    pa, pg = pa.tolist(), pg.tolist()
    ba, bg = b_acc[0].tolist(), b_gyr[0].tolist()
    out_a, out_g = [ba], [bg]
    for k in range(1, n):  # the recursion in plain floats: the same sums as with array rows, far faster
        a, g, wa, wg = pa[k], pg[k], w_acc[k], w_gyr[k]
        ba = [a * ba[0] + wa[0], a * ba[1] + wa[1], a * ba[2] + wa[2]]
        bg = [g * bg[0] + wg[0], g * bg[1] + wg[1], g * bg[2] + wg[2]]
        out_a.append(ba)
        out_g.append(bg)
    b_acc, b_gyr = np.array(out_a), np.array(out_g)
    s_a, s_g = model.white_noise_std(h)
    f_b = truth.f_b + b_acc + rng.normal(0.0, s_a, (n, 3))
    w_b = truth.w_b + b_gyr + rng.normal(0.0, s_g, (n, 3))
    f_i, w_i = model.from_body(f_b, w_b)
    imu = Table(("t", "ax", "ay", "az", "wx", "wy", "wz"), np.column_stack([t, f_i, w_i]))
    return imu, truth, b_acc, b_gyr


def _markov_outliers(p: np.ndarray, rng: np.random.Generator, stay: float = 0.9) -> np.ndarray:
    """Bursty bottom-lock loss: a two-state chain with stationary loss probability ``p[k]``."""
    out = np.zeros(p.size, dtype=bool)
    u = rng.random(p.size)
    for k in range(p.size):
        if k and out[k - 1]:
            out[k] = u[k] < stay
        else:
            pk = min(p[k], 0.95)
            out[k] = u[k] < pk * (1.0 - stay) / max(1.0 - pk, 1e-9)
    return out


def simulate_dvl(traj, suite: Suite, sc: Scenario, duration: float, rng: np.random.Generator, st: SensorSettings,
                 clean: list | None = None) -> Table:
    """A50 samples: DVL-frame velocity, bottom-lock flag, altitude, figure of merit. ``clean``
    (a list) receives the sensed velocity before the white noise and the beams the harbor's
    geometry loses (:func:`beam_geometry`), for :func:`lose_beams`."""
    model = DvlModel.from_config(suite.dvl)

    def altitude_of(s):
        lever_n = np.einsum("nij,j->ni", s.R, model.lever_arm)
        return seafloor_depth(s.p) - (s.p[:, 2] + lever_n[:, 2])

    # Ping times: the rate follows the altitude (looked up on a 10 Hz grid).
    grid = np.arange(0.0, duration + 0.1, 0.1)
    alt_grid = altitude_of(traj.sample(grid))
    jitter = rng.normal(0.0, st.dvl_jitter_s, int(duration * 16) + 16)
    times = []
    t = 0.05
    while t < duration:
        times.append(t)
        alt = float(np.interp(t, grid, alt_grid))
        rate = min(max(15.0 * math.sqrt(2.0 / max(alt, 0.1)), 4.0), 15.0)
        t += 1.0 / rate + jitter[len(times)]
    t = np.asarray(times)
    s = traj.sample(t)
    altitude = altitude_of(s)
    v_true = model.measure(s.v_b, s.w_b)
    # a real A50 is calibrated only so far: a constant scale error and a small misalignment
    scale = 1.0 + rng.normal(0.0, st.dvl_scale_sigma, 3)
    mis = so3_exp(rng.normal(0.0, st.dvl_misalignment_sigma_rad, 3))
    v_sensed = (v_true @ mis.T) * scale
    p_loss = np.full(t.size, sc.dvl_outlier_base)
    for t0, t1, p in sc.dvl_outliers:
        p_loss[(t >= t0) & (t < t1)] = p
    lost = _markov_outliers(p_loss, rng)
    lost |= altitude < model.min_altitude_m
    lost |= altitude > model.max_altitude_m
    lost |= np.linalg.norm(v_true, axis=1) > model.max_speed_m_s
    lost |= np.abs(s.euler[:, 1]) > st.dvl_max_pitch_rad
    v = v_sensed + rng.normal(0.0, st.dvl_white_sigma_m_s, v_true.shape)
    if clean is not None:
        clean.append(v_sensed)
        clean.append(beam_geometry(s, model)[0])
    v[lost] = v_true[lost] + rng.normal(0.0, st.dvl_invalid_noise_m_s, (int(lost.sum()), 3))
    fom = np.where(lost, 10.0, st.dvl_white_sigma_m_s * (1.0 + 0.1 * altitude))
    return Table(
        ("t", "vx", "vy", "vz", "valid", "altitude", "fom"),
        np.column_stack([t + st.dvl_clock_offset_s, v, (~lost).astype(float), np.where(lost, -1.0, altitude), fom]),
    )


#: the A50 loses a beam whose echo comes in at more than this angle to the surface's normal
#: (a grazing return off a steep slope), or off the quay's vertical wall
MAX_BEAM_INCIDENCE_RAD = math.radians(55.0)


def _floor_normal(p: np.ndarray, eps: float = 0.05) -> np.ndarray:
    """Unit normal (pointing up, NED) of the sea floor under horizontal position(s) ``p``."""
    dn = (seafloor_depth(p + [eps, 0.0, 0.0]) - seafloor_depth(p - [eps, 0.0, 0.0])) / (2 * eps)
    de = (seafloor_depth(p + [0.0, eps, 0.0]) - seafloor_depth(p - [0.0, eps, 0.0])) / (2 * eps)
    nrm = np.stack([dn, de, -np.ones_like(dn)], axis=-1)
    return nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)


def beam_geometry(s, model) -> tuple[np.ndarray, np.ndarray]:
    """Where each of the A50's four beams meets the harbor at the samples ``s``: ``(lost, range)``,
    both ``(n, 4)``. A beam is traced from the DVL to the sea floor (three fixed-point steps on the
    floor's depth); it is lost when it meets the quay's wall first, when it meets the floor more
    steeply than :data:`MAX_BEAM_INCIDENCE_RAD`, or beyond the DVL's range (its slant range
    within ``max_altitude_m`` over the beam's tilt)."""
    from vanav.models.dvl import A50_BEAMS

    p0 = s.p + np.einsum("nij,j->ni", s.R, model.lever_arm)
    d = np.einsum("nij,kj->nki", s.R, A50_BEAMS @ model.R_dvl_to_body.T)  # (n, 4, 3) NED directions
    p = p0[:, None, :]
    r = np.maximum((seafloor_depth(p) - p[..., 2]) / np.maximum(d[..., 2], 1e-3), 0.0)
    for _ in range(3):
        hit = p + r[..., None] * d
        r = np.maximum((seafloor_depth(hit) - p[..., 2]) / np.maximum(d[..., 2], 1e-3), 0.0)
    hit = p + r[..., None] * d
    cos_inc = -np.einsum("nki,nki->nk", d, _floor_normal(hit))
    quay_n = np.array([math.cos(FACING), math.sin(FACING), 0.0])  # towards the quay
    towards = d @ quay_n
    r_wall = np.where(towards > 1e-9, -_dock_x(p) / np.maximum(towards, 1e-9), np.inf)
    max_range = model.max_altitude_m / A50_BEAMS[0, 2]
    lost = (r_wall < r) | (cos_inc < math.cos(MAX_BEAM_INCIDENCE_RAD)) | (r > max_range) | (d[..., 2] <= 1e-3)
    return lost, r


def lose_beams(dvl: Table, v_clean: np.ndarray, windows, rng: np.random.Generator, st: SensorSettings,
               geometry: np.ndarray | None = None) -> Table:
    """The four beams of each ping (``beam0..beam3``, ``beam0_valid..``), with single beams losing
    lock in bursts inside ``windows`` and where the harbor's ``geometry`` loses them (``(n, 4)``,
    :func:`beam_geometry`: a steep slope, the quay's wall). A ping all of whose beams keep lock keeps its velocity and
    reports the beams it is solved from (their projections); a ping some beams lost is not valid
    (the A50's rule) and its valid beams measure on their own: the sensed velocity along each
    plus independent noise of the variance whose four-beam solution has the DVL's horizontal
    sigma (``vanav.models.dvl.BEAM_VARIANCE_FACTOR``)."""
    from vanav.models.dvl import A50_BEAMS, BEAM_VARIANCE_FACTOR

    t = dvl.t
    p = np.zeros(t.size)
    for t0, t1, pk in windows:
        p[(t >= t0) & (t < t1)] = pk
    lost = np.column_stack([_markov_outliers(p, rng, stay=0.7) for _ in range(4)])
    if geometry is not None:
        lost |= geometry
    valid = dvl["valid"] > 0.5
    partial = valid & lost.any(axis=1)
    beams = dvl[["vx", "vy", "vz"]] @ A50_BEAMS.T
    sb = math.sqrt(BEAM_VARIANCE_FACTOR) * st.dvl_white_sigma_m_s
    own = v_clean @ A50_BEAMS.T + rng.normal(0.0, sb, (t.size, 4))
    beams[partial] = own[partial]
    beam_ok = valid[:, None] & ~lost
    data = dvl.data.copy()
    data[partial, dvl.columns.index("valid")] = 0.0
    data[partial, dvl.columns.index("altitude")] = -1.0
    from vanav.streams import BEAM_COLUMNS

    return Table(dvl.columns + BEAM_COLUMNS, np.column_stack([data, beams, beam_ok.astype(float)]))


def _bundle_cov(R_ct: np.ndarray, centres_cam: np.ndarray, size_m: float, fx: float, px: float) -> np.ndarray:
    """6x6 covariance of ``T_cam^tag`` ([dt tag frame, dphi camera frame]) for the detected tags."""
    D = float(np.linalg.norm(centres_cam.mean(axis=0)))
    span = size_m
    if len(centres_cam) > 1:
        span += max(float(np.linalg.norm(a - b)) for a in centres_cam for b in centres_cam)
    k = 1.5 / math.sqrt(len(centres_cam))
    s_lat = 0.003 + k * D * px / fx
    s_depth = 0.005 + k * D * D * px / (fx * span)
    s_tilt = 0.001 + k * D * px / (fx * span)
    s_spin = 0.0005 + 0.3 * k * D * px / (fx * span)
    cov = np.zeros((6, 6))
    cov[:3, :3] = R_ct @ np.diag([s_lat**2, s_lat**2, s_depth**2]) @ R_ct.T
    cov[3:, 3:] = np.diag([s_tilt**2, s_tilt**2, s_spin**2])
    return cov


def simulate_tags(traj, suite: Suite, sc: Scenario, duration: float, rng: np.random.Generator, st: SensorSettings,
                  more_rngs=(), corner_rngs=None, detections: list | None = None) -> Table | None:
    """Bundle poses ``T_cam^tag`` with ``n_tags`` and the covariance columns, from every camera
    (camera ``c > 0`` draws from ``more_rngs[c - 1]``); ``None`` if never seen. With several bundles
    or cameras the rows carry ``bundle`` / ``camera`` columns, ordered by time, camera, bundle.

    With ``corner_rngs`` (one generator per camera) ``detections`` receives the
    ``tag_detections`` table: the four corners of every tag each frame saw, the true corners
    through the camera model with the suite's corner noise (``[camera] corner_sigma_px`` per
    coordinate, ``tag_sigma_px`` common to a tag's corners), drawn from those generators only
    (the bundle poses stay as without them); a tag partly outside the frame is not among them."""
    site = TagSite.from_suite(suite)
    several, cams = len(site) > 1, len(suite.cameras) > 1
    rows, seen = [], []
    for c, cam in enumerate(suite.cameras):
        rows += _camera_tag_rows(traj, site.by_camera[c], cam, sc, duration, rng if c == 0 else more_rngs[c - 1], st,
                                 several, c if cams else None, seen if corner_rngs is not None else None)
    if corner_rngs is not None and detections is not None:
        detections.append(_corner_table(traj, suite, seen, corner_rngs, cams))
    if not rows:
        return None
    data = np.array(rows)
    columns = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "n_tags") + TAG_COV_COLUMNS
    columns += (("bundle",) if several else ()) + (("camera",) if cams else ())
    if cams:  # by time, camera, bundle
        keys = [data[:, columns.index(k)] for k in ("bundle", "camera") if k in columns]
        data = data[np.lexsort((*keys, data[:, 0]))]
    return Table(columns, data)


def _corner_table(traj, suite: Suite, seen: list, rngs, cams: bool) -> Table | None:
    """The ``tag_detections`` table of the tags ``seen`` (``(t, camera, bundle, ids, stamp)`` per frame
    and bundle), ordered by time, camera and id; None if none."""
    from vanav.models import TagCornerModel
    from vanav.models.kernels import corner_rows_into

    model = TagCornerModel.from_suite(suite)
    if not seen:
        return None
    truth = traj.sample(np.array([s[0] for s in seen]))
    q = rot_to_quat(truth.R)  # every frame's at once
    chol = [np.linalg.cholesky(model.covariance(c)) for c in range(model.cameras.shape[0])]
    size = [(float(c.image_size[0] - 1), float(c.image_size[1] - 1)) for c in suite.cameras]
    out = []
    h, H, dpc, rot = np.zeros(8), np.zeros((8, 15)), np.zeros((8, 3)), np.zeros((4, 3))
    x = np.zeros(16)
    for i, (_, c, _, ids, t) in enumerate(seen):  # the truth at the frame's time, its stamp in the table
        x[0:3] = truth.p[i]
        x[9:13] = q[i]
        w_px, h_px = size[c]
        for tag_id in sorted(ids):
            if not corner_rows_into(x, model.points[tag_id], model.cameras[c], h, H, dpc, rot):
                continue
            u, v = h[0::2], h[1::2]
            if u.min() < 0.0 or u.max() > w_px or v.min() < 0.0 or v.max() > h_px:
                continue  # a tag partly out of the frame is not detected
            z = h + chol[c] @ rngs[c].standard_normal(8)
            out.append((t, tag_id, *z.tolist(), *((c,) if cams else ())))
    if not out:
        return None
    data = np.array(out)
    columns = ("t", "id") + TAG_CORNER_COLUMNS + (("camera",) if cams else ())
    keys = (data[:, 1], data[:, -1], data[:, 0]) if cams else (data[:, 1], data[:, 0])
    return Table(columns, data[np.lexsort(keys)])


def _camera_tag_rows(traj, bundles, cam, sc: Scenario, duration: float, rng, st: SensorSettings, with_bundle: bool,
                     camera_index, seen_out: list | None = None) -> list:
    """One camera's bundle-pose rows (with a ``bundle`` cell if ``with_bundle``, a ``camera`` cell
    unless ``camera_index`` is None).

    The geometry (which tags each frame could see, at what distance) is computed for every frame
    at once; the random draws then follow frame by frame, bundle by bundle, tag by tag."""
    late = st.camera_clock_offset(0 if camera_index is None else camera_index)
    n = int(math.floor(duration * cam.rate_hz))
    t = (np.arange(n) + 0.5) / cam.rate_hz + rng.normal(0.0, st.cam_jitter_s, n)
    t = t[(t > 0) & (t < duration)]
    truth = traj.sample(t)
    geo = []
    for model in bundles:
        centres = np.array([model.layout[i] for i in sorted(model.layout)])
        R_nt = model.R_tag_n.T
        R_ct = R_nt @ truth.R @ model.R_b_cam.T  # (n, 3, 3): the inverse chain of camera_pose, per frame
        t_ct = (truth.p - model.p_tag_n) @ R_nt.T - R_ct @ model.t_b_cam
        c = np.einsum("nij,nki->nkj", R_ct, centres[None, :, :] - t_ct[:, None, :])  # (n, tags, 3)
        x, y, z = c[..., 0], c[..., 1], c[..., 2]
        ray = t_ct[:, None, :] - centres[None, :, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = ((z > 0.5) & (np.abs(np.arctan2(x, z)) <= 0.5 * cam.hfov_rad)
                  & (np.abs(np.arctan2(y, z)) <= 0.5 * cam.vfov_rad)
                  & (-ray[..., 2] / np.linalg.norm(ray, axis=2) >= math.cos(st.tag_max_view_angle_rad)))
        d = np.linalg.norm(c, axis=2)
        p_det = (1.0 - st.tag_miss) / (1.0 + np.exp(np.clip((d - st.tag_range_50_m) / st.tag_range_width_m, -700, 700)))
        geo.append((model, centres, ok, p_det))
    picked, errs = [], []
    for k in range(t.size):
        if any(a <= t[k] < b for a, b in sc.tag_dropouts) or rng.random() < st.cam_frame_drop:
            continue
        for b, (model, centres, ok, p_det) in enumerate(geo):
            seen = [j for j in np.flatnonzero(ok[k]) if rng.random() < p_det[k, j]]
            if not seen:
                continue
            # this frame's pose again, one matrix at a time: the noise drawn from its covariance
            # (degenerate where two sigmas are equal) stays that of the frame-by-frame simulator
            R_ct, t_ct = model.camera_pose(truth.p[k], truth.R[k])
            cov = _bundle_cov(R_ct, ((centres - t_ct) @ R_ct)[seen], model.size_m, cam.fx, st.pixel_sigma)
            errs.append(rng.multivariate_normal(np.zeros(6), cov))
            picked.append((k, b, len(seen), R_ct, t_ct, cov))
            if seen_out is not None:
                ids = sorted(model.layout)
                seen_out.append((t[k], 0 if camera_index is None else camera_index, b, [ids[j] for j in seen],
                                 t[k] + late))
    if not picked:
        return []
    e = np.array(errs)
    q_meas = rot_to_quat(np.array([p[3] for p in picked]) @ so3_exp(e[:, 3:]))
    iu = np.triu_indices(6)
    tail = [] if camera_index is None else [camera_index]
    return [np.concatenate([[t[k] + late], t_ct + e[i, :3], q_meas[i], [n_seen], cov[iu],
                            [b] if with_bundle else [], tail])
            for i, (k, b, n_seen, _, t_ct, cov) in enumerate(picked)]


def simulate_rtk(traj, duration: float, rng: np.random.Generator, st: SensorSettings) -> Table:
    """The RTK INS reference as recorded: 50 Hz, centimetre position noise, 0.2 deg heading, with
    the 1-sigma accuracies it reports (``sn..syaw``: its noise is exactly that)."""
    t = np.arange(0.0, duration, 1.0 / st.rtk_rate_hz)
    s = traj.sample(t)
    p = s.p + rng.normal(0.0, 1.0, s.p.shape) * np.array([st.rtk_sigma_h_m, st.rtk_sigma_h_m, st.rtk_sigma_v_m])
    v = s.v + rng.normal(0.0, st.rtk_sigma_vel_m_s, s.v.shape)
    eul = s.euler + rng.normal(0.0, 1.0, s.euler.shape) * np.asarray(st.rtk_sigma_att_rad)
    q = rot_to_quat(euler_to_rot(eul[:, 0], eul[:, 1], eul[:, 2]))
    sig = np.r_[st.rtk_sigma_h_m, st.rtk_sigma_h_m, st.rtk_sigma_v_m, [st.rtk_sigma_vel_m_s] * 3, st.rtk_sigma_att_rad]
    cols = STREAMS["rtk"].required + sum(REFERENCE_SIGMA_COLUMNS, ())
    return Table(cols, np.column_stack([t, p, v, q, np.broadcast_to(sig, (t.size, 9))]))  # with its reported accuracy


def simulate_gnss(traj, suite: Suite, duration: float, rng: np.random.Generator, st: SensorSettings) -> Table:
    """Standalone GNSS fixes (lat/lon/alt) with their 1-sigma."""
    t = np.arange(0.5, duration, 1.0 / st.gnss_rate_hz)
    s = traj.sample(t)
    p = s.p + rng.normal(0.0, st.gnss_sigma_m, s.p.shape)
    mu0, l0, h0 = suite.site.origin_rad()
    llh = ned_to_llh(p, mu0, l0, h0)
    return Table(
        ("t", "lat_deg", "lon_deg", "alt_m", "sigma_m"),
        np.column_stack([t, np.degrees(llh[:, 0]), np.degrees(llh[:, 1]), llh[:, 2], np.full(t.size, st.gnss_sigma_m)]),
    )


def initial_state_section(truth, rng: np.random.Generator, st: SensorSettings):
    """``[initial_state]`` as an RTK INS would hand it over at t = 0: the truth plus errors drawn
    from the stated sigmas (so that P0 is honest), zero biases with the turn-on bias spread."""
    sig_p, sig_v = 0.05, 0.02
    sig_rpy = np.array([0.05, 0.05, 0.2])
    p = truth.p[0] + rng.normal(0.0, sig_p, 3)
    v = truth.v[0] + rng.normal(0.0, sig_v, 3)
    rpy = np.degrees(quat_to_euler(truth.q[0])) + rng.normal(0.0, 1.0, 3) * sig_rpy
    return InitialStateConfig(
        t_s=float(truth.t[0]), p_n_m=tuple(map(float, p)), v_n_m_s=tuple(map(float, v)), rpy_deg=tuple(map(float, rpy)),
        b_acc=(0.0, 0.0, 0.0), b_gyro=(0.0, 0.0, 0.0), sigma_p_m=sig_p, sigma_v_m_s=sig_v,
        sigma_rpy_deg=tuple(map(float, sig_rpy)), sigma_b_acc=st.accel_bias0_sigma, sigma_b_gyro=st.gyro_bias0_sigma,
    )


def truth_table(truth, b_acc: np.ndarray, b_gyr: np.ndarray, every: int) -> Table:
    """Exact truth at every ``every``-th IMU sample, with the true body-frame biases."""
    sl = slice(0, None, every)
    return Table(
        ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz", "bax", "bay", "baz", "bgx", "bgy", "bgz"),
        np.column_stack([truth.t[sl], truth.p[sl], truth.v[sl], truth.q[sl], b_acc[sl], b_gyr[sl]]),
    )

