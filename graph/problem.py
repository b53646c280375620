"""One mission as the smoothers see it: keyframes, the IMU between them, the prior, and every
other measurement packed as a factor on the keyframe before it.

States live at keyframes (``X(k)`` Pose3 of the body in NED, ``V(k)`` NED velocity, ``B(k)``
the IMU bias), one every ``1/keyframe_hz`` seconds on an IMU sample. Between keyframes the IMU
is preintegrated into a :class:`gtsam.ImuFactor` (or a :class:`gtsam.CombinedImuFactor` for
random-walk biases; ``MakeSharedD`` with the WGS-84 ``g(mu)`` of the site, the suite's noise
densities and bias random walks). Every other measurement is a factor on the keyframe before
it, evaluated at its own time (see :mod:`vanav.graph._kernels`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vanav.dataset import Dataset
from vanav.earth import gravity
from vanav.errors import DataWarning, InputError
from vanav.geometry import quat_to_rot, so3_exp, so3_left_jacobian
from vanav.measurements import (Events, collect_measurements, collect_tag_corners, collect_tag_poses, initial_state,
                                prepare, tag_model)
from vanav.models.kernels import AID_CORNERS, AID_POSE
from vanav.models import ImuModel, gauss_markov_step
from vanav.runstats import StreamCounts
from vanav.suite import InitialStateConfig

from vanav.graph import _kernels as kern
from vanav.graph.config import GraphConfig
from vanav.graph.gtsam_shims import imu_params, insert_bias, to_bias, to_pose

__all__ = ["Interval", "Measurements", "Problem", "build_problem", "priors"]


def priors(x0: np.ndarray, sig: np.ndarray):
    """Prior factors on ``X(0), V(0), B(0)`` from the initial state and its 1-sigma (15, error order)."""
    R0 = quat_to_rot(x0[9:13])
    cov_X = np.zeros((6, 6))
    cov_X[0:3, 0:3] = np.diag(sig[9:12] ** 2)
    cov_X[3:6, 3:6] = R0.T @ np.diag(sig[0:3] ** 2) @ R0
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(X(0), to_pose(x0), gtsam.noiseModel.Gaussian.Covariance(cov_X)))
    g.add(gtsam.PriorFactorVector(V(0), np.asarray(x0[3:6], float), gtsam.noiseModel.Diagonal.Sigmas(sig[3:6])))
    g.add(gtsam.PriorFactorConstantBias(B(0), to_bias(x0),
                                        gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([sig[6:9], sig[12:15]]))))
    return g


@dataclass
class Measurements:
    """Measurement factors packed for :func:`vanav.graph._kernels.linearize`."""

    t: np.ndarray
    anchor: np.ndarray  # keyframe index
    typ: np.ndarray
    z: np.ndarray
    R: np.ndarray
    lever: np.ndarray
    Rd: np.ndarray
    flag: np.ndarray
    huber: np.ndarray
    sensor: np.ndarray  # names
    dim: np.ndarray  # the measurement's dimension
    pts: np.ndarray | None = None  # a tag's corner points (n x 4 x 3, NED), None without corner factors
    clk: np.ndarray | None = None  # the clock offset (index in Problem.clocks) each is late by, -1: none; None: none at all

    def __len__(self) -> int:
        return self.t.size

    def subset(self, idx) -> "Measurements":
        return Measurements(*(None if getattr(self, f.name) is None else getattr(self, f.name)[idx]
                              for f in dataclasses.fields(self)))


@dataclass
class Problem:
    """One mission, ready for either smoother."""

    ds: Dataset
    cfg: GraphConfig
    t_imu: np.ndarray  # from the start sample on
    f_b: np.ndarray
    w_b: np.ndarray
    g: float
    imu: ImuModel
    params: object  # gtsam.PreintegrationParams or PreintegrationCombinedParams
    x0: np.ndarray
    sig0: np.ndarray
    kf_i: np.ndarray  # IMU index of each keyframe
    kf_t: np.ndarray
    meas: Measurements
    counts: dict[str, StreamCounts]  # acceptance per aiding stream
    initialised_from: str
    cal_sigma: np.ndarray | None = None  # prior 1-sigma of the calibration vector C, None: not estimated
    cams: np.ndarray | None = None  # the packed cameras of the corner factors (vanav.models.kernels.CAM_PARAMS)
    gap_params: object = None  # the preintegration parameters of an interval that bridges an IMU gap
    dvl_cal: bool = False  # C[0:6] is the DVL calibration, estimated (else held at 0 by its prior)
    clocks: tuple = ()  # the aiding sensors whose clock offsets C[6:] are, in order
    ext_col: np.ndarray | None = None  # per camera: where its extrinsics [rotation (3), translation (3)] start in C, -1: not estimated
    lev_col: int = -1  # where the DVL lever arm's correction (3) starts in C, -1: not estimated
    _bias_steps: tuple | None = field(default=None, repr=False)

    @property
    def K(self) -> int:
        return self.kf_t.size

    def new_stats(self, cls, backend: str):
        """A smoother's run statistics (``cls`` a :class:`~vanav.runstats.SmootherStats`) with what
        the problem knows: initial state, IMU samples and gaps, keyframes, stream acceptance."""
        gaps = int(np.sum(np.diff(self.t_imu) > self.cfg.max_imu_dt_s))
        return cls(backend=backend, initialised_from=self.initialised_from, imu_samples=int(self.t_imu.size),
                   imu_gaps_bridged=gaps, streams=dict(self.counts), keyframes=int(self.K),
                   input_faults=[f.message() for f in self.ds.faults])

    @property
    def n_cal(self) -> int:
        """The length of the calibration vector ``C`` (0: none): the DVL's 6, then one per clock."""
        return 0 if self.cal_sigma is None else self.cal_sigma.size

    def on_cal(self, m: "Measurements") -> np.ndarray:
        """Which of ``m`` depend on ``C`` (see :func:`on_cal`)."""
        return on_cal(self, m)

    def _cal_sigmas(self, cov) -> np.ndarray:
        """The 1-sigma of each entry of ``C`` from its covariance (NaN without one)."""
        return np.full(self.n_cal, np.nan) if cov is None else np.sqrt(np.clip(np.diag(cov), 0.0, None))

    def camera_extrinsics(self, cal, cov) -> dict:
        """``{camera name: {...}}`` of the estimated extrinsics in ``C``: the rotation correction
        ``rotation_deg`` (rotation vector ``phi``, ``R_b^cam = Exp(phi) R_b^cam(suite)``, camera
        frame) and ``translation_m`` (added to the suite's ``t_b_cam_m``), each with its 1-sigma."""
        if self.ext_col is None or cal is None:
            return {}
        sd = self._cal_sigmas(cov)
        out = {}
        for c, col in enumerate(self.ext_col.tolist()):
            if col < 0:
                continue
            name = self.ds.suite.cameras[c].name if c < len(self.ds.suite.cameras) else f"camera{c}"
            out[name] = {"rotation_deg": np.degrees(cal[col:col + 3]).tolist(),
                         "rotation_sigma_deg": np.degrees(sd[col:col + 3]).tolist(),
                         "translation_m": cal[col + 3:col + 6].tolist(), "translation_sigma_m": sd[col + 3:col + 6].tolist()}
        return out

    def dvl_lever_arm(self, cal, cov) -> dict:
        """The DVL lever arm with the estimated correction (``lever_arm_m``, body frame) and its
        1-sigma (``sigma_m``); empty when it is not estimated."""
        if self.lev_col < 0 or cal is None:
            return {}
        sd = self._cal_sigmas(cov)
        base = np.asarray(self.ds.suite.dvl.lever_arm_m, dtype=float)
        c = self.lev_col
        return {"lever_arm_m": (base + cal[c:c + 3]).tolist(), "correction_m": cal[c:c + 3].tolist(),
                "sigma_m": sd[c:c + 3].tolist()}

    def clock_offsets(self, cal, cov) -> dict:
        """``{sensor: (offset [s], 1-sigma [s])}`` of the estimated clocks in ``C`` (and its covariance)."""
        if not self.clocks or cal is None:
            return {}
        sd = self._cal_sigmas(cov)
        return {name: (float(cal[6 + i]), float(sd[6 + i])) for i, name in enumerate(self.clocks)}

    @property
    def combined(self) -> bool:
        return self.cfg.bias_model == "random-walk"

    def preintegrate(self, k: int, bias: gtsam.imuBias.ConstantBias):
        """The IMU from keyframe ``k`` to ``k+1`` (gaps longer than ``max_imu_dt_s`` in sub-steps)."""
        i0, i1 = self.kf_i[k], self.kf_i[k + 1]
        return preintegrate(self, self.t_imu[i0:i1 + 1], self.f_b[i0:i1], self.w_b[i0:i1], bias)

    def interval(self, k: int) -> "Interval":
        """What the fixed-lag smoother needs of keyframe ``k``'s interval (to ``k+1``)."""
        i0, i1 = int(self.kf_i[k]), int(self.kf_i[k + 1])
        m0, m1 = np.searchsorted(self.meas.anchor, [k, k + 1], side="left")
        iv = Interval(k, float(self.kf_t[k]), float(self.kf_t[k + 1]), self.t_imu[i0:i1 + 1], self.f_b[i0:i1 + 1],
                      self.w_b[i0:i1 + 1], self.meas.subset(slice(m0, m1)), int(m0))
        if m1 > m0 and self.meas.t[m0:m1].max() > iv.t1:  # anchored before their interval (clock offsets)
            i2 = int(min(np.searchsorted(self.t_imu, self.meas.t[m0:m1].max()) + 1, self.t_imu.size - 1))
            iv.imu_meas = (self.t_imu[i0:i2 + 1], self.f_b[i0:i2 + 1], self.w_b[i0:i2 + 1])
        return iv

    def bias_steps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(phi, sd)`` of every keyframe interval's Gauss-Markov bias step (K-1 x 6, ``[acc, gyro]``):
        ``b(k+1) = phi b(k) + w``, ``w ~ N(0, sd^2)`` -- the shared IMU model's exact discretisation
        of eqs. (15), (17)."""
        if self._bias_steps is None:
            steps = [bias_step(self.imu, float(dt)) for dt in np.diff(self.kf_t)]
            self._bias_steps = (np.array([s[0] for s in steps]).reshape(-1, 6),
                                np.array([s[1] for s in steps]).reshape(-1, 6))
        return self._bias_steps

    def motion_factors(self, k: int, bias_k: gtsam.imuBias.ConstantBias, bias_k1: gtsam.imuBias.ConstantBias,
                       with_bias_factor: bool = True, lin_point: gtsam.Values | None = None):
        """``(factors, pim)``: the IMU factor from keyframe ``k`` to ``k+1`` and, for Gauss-Markov
        biases, the bias factor (see :func:`motion_factors`)."""
        step = None if self.combined or not with_bias_factor else tuple(a[k] for a in self.bias_steps())
        return motion_factors(self, k, self.preintegrate(k, bias_k), bias_k, bias_k1, step, lin_point)

    def linearize(self, xk: np.ndarray, meas: Measurements | None = None, want_jac: bool = True, cal=None,
                  first_kf: int = 0):
        """``(A, b, e2, wt, dim)`` for the measurements (all by default) at keyframe states ``xk``
        (rows: keyframes ``first_kf, first_kf + 1, ...``) and DVL calibration ``cal`` (columns 0:15
        keyframe tangents, 15:21 the calibration)."""
        m = self.meas if meas is None else meas
        anchor = m.anchor - first_kf if first_kf else m.anchor
        return _linearize(self, xk, self.kf_t[first_kf:], self.kf_i[first_kf:], self.t_imu, self.f_b, self.w_b, anchor,
                          m, cal, want_jac)


@dataclass
class Interval:
    """One keyframe interval as the fixed-lag smoother consumes it: keyframe ``k`` at ``t0`` to
    ``k+1`` at ``t1``, the IMU samples from the one of ``k`` to the one of ``k+1`` (inclusive,
    body frame, as :class:`Problem` holds them), the measurements anchored at ``k`` (their
    ``anchor`` ignored) and the index of the first of them in the mission's numbering."""

    k: int
    t0: float
    t1: float
    t: np.ndarray
    f: np.ndarray
    w: np.ndarray
    meas: Measurements
    first: int = 0
    # the IMU samples from keyframe k over every measurement's time, where that runs past ``t1``
    # (measurements anchored early for their clock offset); None: ``t, f, w``
    imu_meas: tuple | None = None


def preintegrate(prob, t: np.ndarray, f: np.ndarray, w: np.ndarray, bias: gtsam.imuBias.ConstantBias):
    """The samples ``f[j], w[j]`` held from ``t[j]`` to ``t[j+1]``, preintegrated with ``prob``'s
    parameters (``params``, ``gap_params``, ``combined``, ``cfg.max_imu_dt_s``); an interval longer
    than ``max_imu_dt_s`` in equal sub-steps, and with the gap parameters."""
    dt = (t[1:] - t[:-1]).tolist()
    mx = prob.cfg.max_imu_dt_s
    params = prob.gap_params if prob.gap_params is not None and max(dt, default=0.0) > mx else prob.params
    pim = (gtsam.PreintegratedCombinedMeasurements if prob.combined else gtsam.PreintegratedImuMeasurements)(
        params, bias)
    step = pim.integrateMeasurement
    for fj, wj, h in zip(f, w, dt):
        if h <= mx:
            step(fj, wj, h)
        else:
            n = int(math.ceil(h / mx))
            for _ in range(n):
                step(fj, wj, h / n)
    return pim


def bias_step(imu: ImuModel, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(phi, sd)`` (6, ``[acc, gyro]``) of the Gauss-Markov bias step over ``dt``:
    ``b(k+1) = phi b(k) + w``, ``w ~ N(0, sd^2)``."""
    pa, sa = gauss_markov_step(imu.t_acc_s, imu.accel_random_walk, dt)
    pg, sg = gauss_markov_step(imu.t_gyro_s, imu.gyro_random_walk, dt)
    return np.array([pa, pa, pa, pg, pg, pg]), np.maximum(np.array([sa, sa, sa, sg, sg, sg]), 1e-12)


def motion_factors(prob, k: int, pim, bias_k: gtsam.imuBias.ConstantBias, bias_k1: gtsam.imuBias.ConstantBias,
                   step: tuple | None, lin_point: gtsam.Values | None = None):
    """``(factors, pim)``: the IMU factor of ``pim`` from keyframe ``k`` to ``k+1`` and, with a
    Gauss-Markov bias ``step`` ``(phi, sd)`` (None: no bias factor), the bias factor -- a linear
    function of the two biases, so its linear container is exact at any linearisation point.
    ``lin_point``: a Values already holding ``B(k) = bias_k`` and ``B(k+1) = bias_k1`` (and maybe
    more) for the bias factor's container, instead of a new one."""
    if prob.combined:
        return [gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim)], pim
    out = [gtsam.ImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), pim)]
    if step is None:
        return out, pim
    phi, sd = step
    b0, b1 = bias_k.vector(), bias_k1.vector()
    jf = gtsam.JacobianFactor(B(k), -np.diag(phi / sd), B(k + 1), np.diag(1.0 / sd), -(b1 - phi * b0) / sd,
                              gtsam.noiseModel.Unit.Create(6))
    lp = lin_point
    if lp is None:
        lp = gtsam.Values()
        insert_bias(lp, B(k), bias_k)
        insert_bias(lp, B(k + 1), bias_k1)
    out.append(gtsam.LinearContainerFactor(jf, lp))
    return out, pim


def linearize_interval(prob, iv: Interval, x: np.ndarray, cal=None, want_jac: bool = True):
    """``(A, b, e2, wt, dim)`` of an interval's measurements at keyframe state ``x`` (see
    :meth:`Problem.linearize`), from the interval's own IMU samples."""
    t, f, w = iv.imu_meas if iv.imu_meas is not None else (iv.t, iv.f, iv.w)
    return _linearize(prob, x[None, :], np.array([iv.t0, iv.t1]), np.array([0, iv.t.size - 1], dtype=np.int64), t,
                      f, w, np.zeros(len(iv.meas), dtype=np.int64), iv.meas, cal, want_jac)


#: the sensors whose rows the DVL calibration enters (on the calibration's key)
DVL_SENSORS = ("dvl", "dvl_beam")

#: the clock each sensor's measurements are stamped by (``[graph] clock_offsets``): the DVL's,
#: and the camera's ("camera"; with several cameras seen, one each: "camera:<name>")
_CLOCK_OF = {"dvl": "dvl", "dvl_beam": "dvl", "tag_position": "camera", "tag_heading": "camera",
             "tag_corners": "camera", "tag_pose": "camera"}


def _R_dvl(prob) -> np.ndarray:
    """The DVL's rotation into the body (a beam's calibrated prediction needs its direction in the DVL frame)."""
    if getattr(prob, "R_dvl", None) is not None:
        return np.ascontiguousarray(prob.R_dvl, dtype=float)
    dv = prob.ds.suite.dvl if getattr(prob, "ds", None) is not None else None
    return np.ascontiguousarray(dv.R_dvl_to_body if dv is not None else np.eye(3), dtype=float)


_NO_PTS, _NO_CAMS, _NO_EXT, _NO_JL = np.zeros((0, 4, 3)), np.zeros((1, 21)), np.full(1, -1, dtype=np.int64), np.eye(3)[None]


def on_cal(prob, m: Measurements) -> np.ndarray:
    """Which of ``m`` depend on the calibration vector ``C`` of ``prob`` (their factors take
    ``X, V, C``): the DVL's with its calibration estimated, and every measurement whose clock
    offset is."""
    dvl_cal = bool(getattr(prob, "dvl_cal", prob.cal_sigma is not None))
    out = np.isin(m.sensor, DVL_SENSORS) if dvl_cal else np.zeros(len(m), dtype=bool)
    if m.clk is not None:
        out |= m.clk >= 0
    ext = getattr(prob, "ext_col", None)
    if ext is not None:
        out |= (m.typ == AID_CORNERS) & (ext[np.clip(m.flag, 0, ext.size - 1)] >= 0)
    if getattr(prob, "lev_col", -1) >= 0:
        out |= np.isin(m.sensor, DVL_SENSORS)
    return out


def _cameras_at(prob, cal):
    """``(packed cameras, per-camera C column of its extrinsics, per-camera Jl(phi))`` at the
    calibration ``cal``: each estimated camera's ``R_b^cam = Exp(phi) R0``, ``t_b^cam = t0 + dt``."""
    cams = getattr(prob, "cams", None)
    ext = getattr(prob, "ext_col", None)
    if cams is None:
        return _NO_CAMS, _NO_EXT, _NO_JL
    if ext is None or cal is None:
        return cams, np.full(cams.shape[0], -1, dtype=np.int64), np.tile(np.eye(3), (cams.shape[0], 1, 1))
    out = cams.copy()
    jl = np.tile(np.eye(3), (cams.shape[0], 1, 1))
    for c, col in enumerate(ext.tolist()):
        if col < 0:
            continue
        phi = np.asarray(cal[col:col + 3], dtype=float)
        out[c, 9:18] = (so3_exp(phi) @ cams[c, 9:18].reshape(3, 3)).ravel()
        out[c, 18:21] = cams[c, 18:21] + cal[col + 3:col + 6]
        jl[c] = so3_left_jacobian(phi)
    return out, ext, jl


def _no_clk(n: int) -> np.ndarray:
    return np.full(n, -1, dtype=np.int64)


def _n_cal(prob) -> int:
    sig = getattr(prob, "cal_sigma", None)
    return 0 if sig is None else int(sig.size)


def _linearize(prob, xk, kf_t, kf_i, t, f, w, anchor, m: Measurements, cal, want_jac: bool):
    """The compiled linearisation of measurements ``m`` anchored at keyframes ``anchor`` (rows of
    ``xk``, ``kf_t``, ``kf_i``) with the IMU samples ``t, f, w``, into fresh arrays."""
    n = len(m)
    W = m.z.shape[1]
    A = np.zeros((n, W, 15 + max(6, _n_cal(prob))))
    b = np.zeros((n, W))
    e2 = np.zeros(n)
    wt = np.zeros(n)
    dim = np.zeros(n, dtype=np.int64)
    kern.linearize(xk, kf_t, kf_i, t, f, w, prob.g, prob.cfg.max_imu_dt_s, anchor, m.t, m.typ, m.z, m.R, m.lever, m.Rd,
                   m.flag, m.huber, np.zeros(max(6, _n_cal(prob))) if cal is None else np.asarray(cal, dtype=float),
                   bool(getattr(prob, "dvl_cal", prob.cal_sigma is not None)), _R_dvl(prob),
                   _NO_PTS if m.pts is None else m.pts, *_cameras_at(prob, cal),
                   _no_clk(n) if m.clk is None else m.clk, int(getattr(prob, "lev_col", -1)), want_jac, A, b, e2, wt, dim)
    return A, b, e2, wt, dim


def check_imu_densities(suite) -> None:
    """The factor graphs need white-noise densities above 0: one line naming the key otherwise."""
    for key in ("accel_noise_density", "gyro_noise_density"):
        if not getattr(suite.imu, key) > 0.0:
            raise InputError(f"[imu] {key} = {getattr(suite.imu, key):g}: the factor graphs need a white-noise density "
                             "above 0 (a noiseless IMU makes the preintegrated covariance singular)")


def dvl_calibration_sigma(suite, cfg: GraphConfig) -> np.ndarray | None:
    """The prior 1-sigma of the DVL calibration (scale x3, misalignment x3 [rad]) when the graphs
    estimate it (``[graph] dvl_calibration = "auto"`` and the suite gives a sigma), else None."""
    dv = suite.dvl
    if cfg.dvl_calibration != "auto" or dv is None or not (dv.scale_sigma > 0 or dv.misalignment_sigma_deg > 0):
        return None
    return np.array([max(dv.scale_sigma, 1e-9)] * 3 + [max(math.radians(dv.misalignment_sigma_deg), 1e-9)] * 3)


def _midpoints(a: np.ndarray) -> np.ndarray:
    """Each sample replaced by the mean of it and the next: the value at the middle of the
    interval it is held over. Holding the sample itself (zero-order hold) lags the motion by half
    an IMU interval, which in 3-deg roll waves is an attitude error several times the batch
    smoother's own roll/pitch 1-sigma."""
    out = np.array(a, dtype=float)
    out[:-1] = 0.5 * (out[:-1] + out[1:])
    return np.ascontiguousarray(out)


#: the Huber thresholds [sigma] that apply unless ``[graph] huber`` sets them (0 there: none): a
#: tag's corners (8 dof; 4.5 sigma is past the 99.5 % point of their norm) -- a misread corner,
#: a reflection or a corner off by hundreds of pixels would otherwise pull with full weight
DEFAULT_HUBER = {"tag_corners": 4.5}


def huber_threshold(cfg: GraphConfig, sensor: str) -> float:
    """The Huber threshold of ``sensor``'s factors (0: Gaussian)."""
    v = cfg.huber.get(sensor, DEFAULT_HUBER.get(sensor))
    return float(v or 0.0)


def tag_factor_of(ds: Dataset, cfg: GraphConfig) -> str | None:
    """The tag factor the graphs use on ``ds`` (``[graph] tag_factor``; ``"auto"``: the corners
    where the dataset has ``tag_detections``, else the bundle pose), None without tag aiding.
    ``"corners"`` without detections stops with one line."""
    if "tags" not in cfg.aids or ds.suite.tags is None:
        return None
    kind = cfg.tag_factor
    has = ds.tag_detections is not None and len(ds.tag_detections) > 0
    if kind == "auto":
        return "corners" if has else "bundle-pose"
    if kind == "corners" and not has:
        raise InputError(f"{ds.name}: [graph] tag_factor = \"corners\" needs each tag's corners (tag_detections.csv, "
                         "or a bag's apriltag_msgs detections), and this dataset has none; use \"bundle-pose\"")
    return kind


def _aid_columns(ds: Dataset, cfg: GraphConfig, aids, kf_t) -> tuple[list, dict]:
    """``(columns, counts)``: the measurement columns (see :func:`_join`) of the shared layer's aids
    of the streams ``aids`` between the first and last keyframe, and their acceptance counts."""
    items, counts, _ = collect_measurements(ds, aids, cfg.use_front_end_cov, cfg.heading_gradient,
                                            t_min=kf_t[0], t_max=kf_t[-1])
    ev = Events.pack([aid for _, aid in items])
    tm = np.array([t for t, _ in items], dtype=float)
    cam = np.array([-1 if aid.camera is None else aid.camera for _, aid in items], dtype=np.int64)
    return [tm, ev.typ, ev.z, ev.R, ev.lever, ev.Rd, ev.flag, np.array(ev.sensor, dtype=object), ev.dim, None, cam], counts


def _corner_columns(c) -> list:
    """The measurement columns of tag corner factors (see :func:`build_problem`)."""
    n = len(c)
    return [c.t, np.full(n, AID_CORNERS, dtype=np.int64), c.z, c.R, np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)),
            c.camera.astype(np.int64), np.full(n, "tag_corners", dtype=object), np.full(n, 8, dtype=np.int64), c.points,
            c.camera.astype(np.int64)]


def _pose_columns(p) -> list:
    """The measurement columns of 6-DoF tag pose factors."""
    n = len(p)
    return [p.t, np.full(n, AID_POSE, dtype=np.int64), p.p, p.cov, np.zeros((n, 3)), p.R_bn, np.zeros(n, dtype=np.int64),
            np.full(n, "tag_pose", dtype=object), np.full(n, 6, dtype=np.int64), None,
            np.zeros(n, dtype=np.int64) if p.camera is None else np.asarray(p.camera, dtype=np.int64)]


def _join(a: list, b: list) -> list:
    """Two sets of measurement columns ``[t, typ, z, R, lever, Rd, flag, sensor, dim, pts, camera]`` as
    one, in time order (stable: at one instant ``a``'s first), ``z`` and ``R`` widened to the
    widest (unit variance beyond a measurement's dimension)."""
    W = max(a[3].shape[1], b[3].shape[1])
    out = []
    for i, (x, y) in enumerate(zip(a, b)):
        if i in (2, 3):  # z, R: widen to W
            xs = []
            for v in (x, y):
                if i == 2:
                    w = np.zeros((v.shape[0], W))
                    w[:, :v.shape[1]] = v
                else:
                    w = np.tile(np.eye(W), (v.shape[0], 1, 1))
                    w[:, :v.shape[1], :v.shape[2]] = v
                xs.append(w)
            out.append(np.concatenate(xs))
        elif i == 9:  # corner points: zeros for the others
            xs = [np.zeros((len(a[0]), 4, 3)) if x is None else x, np.zeros((len(b[0]), 4, 3)) if y is None else y]
            out.append(np.concatenate(xs))
        else:
            out.append(np.concatenate([np.asarray(x), np.asarray(y)]))
    order = np.argsort(out[0], kind="stable")
    return [v[order] for v in out]


def build_problem(ds: Dataset, cfg: GraphConfig | None = None) -> Problem:
    """Keyframes, IMU, initial state and packed measurements of a dataset."""
    ds = prepare(ds)
    cfg = cfg or GraphConfig.from_suite(ds.suite)
    check_imu_densities(ds.suite)
    imu = ImuModel.from_config(ds.suite.imu)
    f_b, w_b = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    k0, x0, source = initial_state(ds, tag_model(ds), f_b)
    t_imu = np.ascontiguousarray(ds.imu.t[k0:])
    f_b, w_b = _midpoints(f_b[k0:]), _midpoints(w_b[k0:])
    if t_imu.size < 2:
        raise InputError(f"{ds.name}: fewer than two IMU samples after the initial state")
    # keyframes on IMU samples, every 1/keyframe_hz seconds
    grid = np.arange(t_imu[0], t_imu[-1] + 1e-9, 1.0 / cfg.keyframe_hz)
    kf_i = np.unique(np.searchsorted(t_imu, grid - 1e-9).clip(0, t_imu.size - 1))
    if kf_i[-1] != t_imu.size - 1:
        kf_i = np.append(kf_i, t_imu.size - 1)
    kf_t = t_imu[kf_i]
    kind = tag_factor_of(ds, cfg)
    aids = cfg.aids if kind in ("bundle-pose", None) else tuple(a for a in cfg.aids if a != "tags")
    cols, counts = _aid_columns(ds, cfg, aids, kf_t)
    cams = None
    if kind == "corners":
        corners, tag_counts = collect_tag_corners(ds, t_min=kf_t[0], t_max=kf_t[-1])
        if len(corners) == 0 and cfg.tag_factor == "auto" and ds.tag_pose is not None:
            warnings.warn(f"{ds.name}: none of the {tag_counts.total} tags' corners could be used "
                          f"({', '.join(f'{k} {v}' for k, v in tag_counts.rejected.items() if v)}): the bundle poses "
                          "aid instead ([graph] tag_factor = \"auto\")", DataWarning, stacklevel=2)
            kind = "bundle-pose"
            tag_cols, tag_only = _aid_columns(ds, cfg, ("tags",), kf_t)
            counts.update(tag_only)
            cols = _join(cols, tag_cols)
        else:
            counts["tags"] = tag_counts
            cols = _join(cols, _corner_columns(corners))
            cams = corners.model.cameras
    elif kind == "full-pose":
        poses, tag_counts = collect_tag_poses(ds, cfg.use_front_end_cov, t_min=kf_t[0], t_max=kf_t[-1])
        if poses is not None:
            counts["tags"] = tag_counts
            cols = _join(cols, _pose_columns(poses))
    tm, typ, z, R, lever, Rd, flag, sensor, dim, pts, cam = cols
    # anchor: the keyframe at or before the measurement (the last keyframe only for t == t_K)
    anchor = np.clip(np.searchsorted(kf_t, tm + 1e-12, side="right") - 1, 0, max(kf_t.size - 2, 0))
    huber = np.array([huber_threshold(cfg, s) for s in sensor])
    meas = Measurements(tm, anchor.astype(np.int64), typ, z, R, lever, Rd, flag, huber, sensor, dim, pts)
    init = ds.suite.initial_state or InitialStateConfig()
    g = float(gravity(ds.suite.site.latitude_rad))
    params = imu_params(imu, g, cfg.integration_sigma, cfg.bias_model == "random-walk")
    gap_params = None
    if np.any(np.diff(t_imu) > cfg.max_imu_dt_s):
        gap_params = imu_params(imu, g, cfg.integration_sigma, cfg.bias_model == "random-walk", cfg.gap_accel_psd,
                                cfg.gap_gyro_psd)
    cal_sigma = dvl_calibration_sigma(ds.suite, cfg) if np.any(np.isin(meas.sensor, DVL_SENSORS)) else None
    dvl_cal = cal_sigma is not None
    clocks: tuple = ()
    if cfg.clock_offsets == "estimate":
        kind_of = np.array([_CLOCK_OF.get(x, "") for x in sensor], dtype=object)
        seen = sorted(set(cam[kind_of == "camera"].tolist()))
        camera_clocks = ["camera"]
        if len(seen) > 1:  # several cameras: a clock each, "camera:<name>", in the suite's order
            names = [c.name for c in ds.suite.cameras]
            camera_clocks = [f"camera:{names[c] if 0 <= c < len(names) else c}" for c in seen]
            for c, name in zip(seen, camera_clocks):
                kind_of[(kind_of == "camera") & (cam == c)] = name
        clocks = tuple(k for k in ["dvl", *camera_clocks] if np.any(kind_of == k))
        if clocks:
            meas.clk = np.array([clocks.index(k) if k in clocks else -1 for k in kind_of], dtype=np.int64)
            # anchored at the keyframe before the earliest instant the offset's prior allows
            late = np.where(meas.clk >= 0, 5.0 * cfg.clock_offset_sigma_s, 0.0)
            meas.anchor = np.clip(np.searchsorted(kf_t, tm - late + 1e-12, side="right") - 1, 0,
                                  max(kf_t.size - 2, 0)).astype(np.int64)
            order = np.lexsort((np.arange(len(meas)), meas.anchor))  # by keyframe, stable
            meas = meas.subset(order)
            cal_sigma = np.concatenate([cal_sigma if dvl_cal else np.ones(6), np.full(len(clocks), cfg.clock_offset_sigma_s)])
    ext_col = None
    if cfg.camera_extrinsics == "estimate" and cams is not None:
        seen = sorted(set(meas.flag[meas.typ == AID_CORNERS].tolist()))
        if seen:
            base = cal_sigma if cal_sigma is not None else np.ones(6)  # the DVL's block held at 0 by its prior
            ext_col = np.full(cams.shape[0], -1, dtype=np.int64)
            block = np.array([math.radians(cfg.extrinsics_sigma_deg)] * 3 + [cfg.extrinsics_sigma_m] * 3)
            for i, c in enumerate(seen):
                ext_col[c] = base.size + 6 * i
            cal_sigma = np.concatenate([base, np.tile(block, len(seen))])
    lev_col = -1
    if cfg.dvl_lever_arm == "estimate" and np.any(np.isin(meas.sensor, DVL_SENSORS)):
        base = cal_sigma if cal_sigma is not None else np.ones(6)
        lev_col = int(base.size)
        cal_sigma = np.concatenate([base, np.full(3, cfg.lever_arm_sigma_m)])
    return Problem(ds, cfg, t_imu, f_b, w_b, g, imu, params, x0.astype(float),
                   init.sigmas(), kf_i.astype(np.int64), kf_t, meas, counts, source, cal_sigma, cams, gap_params,
                   dvl_cal=dvl_cal, clocks=clocks, ext_col=ext_col, lev_col=lev_col)
