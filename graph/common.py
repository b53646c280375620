"""What the fixed-lag and the batch smoother share: settings, keyframes, IMU preintegration,
priors, the packed measurement factors and the trajectory they write.

States live at keyframes (``X(k)`` Pose3 of the body in NED, ``V(k)`` NED velocity, ``B(k)``
the IMU bias), one every ``1/keyframe_hz`` seconds on an IMU sample. Between keyframes the IMU
is preintegrated into a :class:`gtsam.CombinedImuFactor` (``MakeSharedD`` with the WGS-84
``g(mu)`` of the site, the suite's noise densities and bias random walks). Every other
measurement is a factor on the keyframe before it, evaluated at its own time (see
:mod:`vanav.graph._kernels`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vanav.dataset import Dataset
from vanav.earth import gravity
from vanav.errors import InputError
from vanav.geometry import quat_to_rot, rot_to_quat
from vanav.measurements import STREAMS, collect_measurements, complete_suite, initial_state, tag_model
from vanav.models import ImuModel, gauss_markov_step
from vanav.suite import InitialStateConfig, Suite, extension_table
from vanav.trajectory import Trajectory

from vanav.graph import _kernels as kern

__all__ = ["GraphConfig", "Problem", "build_problem", "keyframe_trajectory", "C"]

#: the key of the DVL calibration vector ``[scale (3), misalignment (3)]``
C = gtsam.symbol("c", 0)


#: the settings that take one of a few words, and those words (the first is the default)
_CHOICES = {
    "optimizer": ("levenberg-marquardt", "gauss-newton"),
    "init": ("mekf", "imu"),
    "output": ("imu", "keyframes"),
    "bias_model": ("gauss-markov", "random-walk"),
    "factorization": ("qr", "cholesky"),
    "dvl_calibration": ("auto", "off"),
    "heading_gradient": ("exact", "paper"),
}


@dataclass(frozen=True)
class GraphConfig:
    """Factor-graph settings (the ``[graph]`` section of suite.toml, a vanav extension).

    * ``keyframe_hz``: keyframe rate (default 10 Hz); ``lag_s``: fixed-lag window (default 5 s);
    * ``aids``: the streams used (as ``[mekf]``); ``use_front_end_cov``, ``heading_gradient``:
      as ``[mekf]``, so both backends see the same measurements;
    * ``huber``: Huber threshold (in sigmas of the whitened residual) per sensor name
      (``dvl``, ``tag_position``, ``tag_heading``, ``gnss``, ``position``); absent = Gaussian;
    * ``optimizer``: ``"levenberg-marquardt"`` (default) or ``"gauss-newton"`` for the batch;
      ``max_iterations``, ``tolerance`` (relative cost decrease that ends it);
    * ``init``: the batch's initial guess, ``"mekf"`` (default) or ``"imu"`` (IMU prediction
      from the initial state alone);
    * ``output``: ``"imu"`` (every IMU sample, default) or ``"keyframes"``;
    * ``relinearize_rad``, ``relinearize_m_s``: the fixed-lag smoother relinearises a
      measurement factor when its keyframe's attitude or velocity moved this far from the
      linearisation point (checked every ``relinearize_every_s``);
    * ``bias_model``: ``"gauss-markov"`` (default: the paper's first-order Gauss-Markov biases,
      eqs. (15), (17), as the MEKF -- a ``gtsam.ImuFactor`` per interval and a linear factor
      ``b(k+1) = exp(-dt/T) b(k) + w``) or ``"random-walk"`` (``gtsam.CombinedImuFactor``);
    * ``dvl_calibration``: ``"auto"`` (default) estimates the DVL's residual scale factors and
      misalignment (one 6-vector for the mission, prior from ``[dvl] scale_sigma`` and
      ``misalignment_sigma_deg``) when the suite gives them; ``"off"`` never does;
    * ``factorization``: iSAM2's, ``"qr"`` (default, robust) or ``"cholesky"`` (faster; with the
      DVL calibration estimated it reports indeterminate systems that are not, and restarts);
    * ``covariance_every_s``: the fixed-lag smoother's marginal covariances are computed this
      often (iSAM2: about 0.1 ms for the newest keyframe, a few ms for the first of the old keyframes
      leaving the window together) and interpolated between;
    * ``marginalize_every_s``: the fixed-lag smoother marginalises old keyframes a block of this
      length (at most ``lag_s``) at a time (the window spans ``lag_s`` to ``lag_s + marginalize_every_s``): iSAM2
      re-eliminates the whole window whenever it marginalises (on exp1-s3 the updates took 3.1 s
      marginalising at every keyframe, 0.5 s in 2.5-s blocks), and the first marginal asked of a
      leaving block recomputes the Bayes tree's shortcuts down the window; 1-s blocks take 1.5x
      the time of the default 2.5 s, 5-s blocks are no faster; 0 = at every update;
    * ``integration_sigma``: GTSAM's preintegration integration noise [m/s/sqrt(Hz)];
    * ``max_imu_dt_s``: longer IMU intervals are gaps, bridged in sub-steps and counted.
    """

    keyframe_hz: float = 10.0
    lag_s: float = 5.0
    aids: tuple = ("dvl", "tags")
    use_front_end_cov: bool = True
    heading_gradient: str = "exact"
    huber: dict = field(default_factory=dict)
    optimizer: str = "levenberg-marquardt"
    max_iterations: int = 20
    tolerance: float = 1e-5
    init: str = "mekf"
    output: str = "imu"
    relinearize_rad: float = 0.002
    relinearize_m_s: float = 0.02
    relinearize_every_s: float = 1.0
    covariance_every_s: float = 0.5
    marginalize_every_s: float = 2.5
    factorization: str = "qr"
    bias_model: str = "gauss-markov"
    dvl_calibration: str = "auto"
    integration_sigma: float = 1e-4
    max_imu_dt_s: float = 0.05

    def __post_init__(self):
        if not (0.1 <= self.keyframe_hz <= 1000.0):
            raise InputError(f"[graph] keyframe_hz: {self.keyframe_hz!r} is not in [0.1, 1000]")
        if not (self.lag_s > 0.0):
            raise InputError(f"[graph] lag_s: {self.lag_s!r} must be > 0")
        if not (self.marginalize_every_s >= 0.0):
            raise InputError(f"[graph] marginalize_every_s: {self.marginalize_every_s!r} must be >= 0")
        for key, allowed in _CHOICES.items():
            if getattr(self, key) not in allowed:
                raise InputError(f"[graph] {key}: {getattr(self, key)!r} is not {' or '.join(allowed)}")
        unknown = set(self.aids) - set(STREAMS)
        if unknown:
            raise InputError(f"[graph] aids: unknown stream(s) {', '.join(sorted(unknown))}")
        for k, v in self.huber.items():
            if v is not None and not (float(v) > 0.0):
                raise InputError(f"[graph] huber.{k}: {v!r} must be > 0")
        if int(self.max_iterations) < 1:
            raise InputError("[graph] max_iterations must be >= 1")

    @classmethod
    def from_suite(cls, suite: Suite, **changes) -> "GraphConfig":
        return cls(**{**extension_table(suite, "graph", cls), **changes})


def imu_params(imu: ImuModel, g: float, integration_sigma: float, combined: bool):
    """GTSAM preintegration parameters in NED with the suite's densities (continuous-time)."""
    p = (gtsam.PreintegrationCombinedParams if combined else gtsam.PreintegrationParams).MakeSharedD(g)
    p.setAccelerometerCovariance(np.eye(3) * imu.accel_noise_density**2)
    p.setGyroscopeCovariance(np.eye(3) * imu.gyro_noise_density**2)
    p.setIntegrationCovariance(np.eye(3) * integration_sigma**2)
    if combined:
        p.setBiasAccCovariance(np.eye(3) * max(imu.accel_random_walk, 1e-9) ** 2)
        p.setBiasOmegaCovariance(np.eye(3) * max(imu.gyro_random_walk, 1e-12) ** 2)
    return p


def to_pose(x) -> gtsam.Pose3:
    """``Pose3`` of a state 16-vector (its quaternion is unit: the filters and graphs keep it so)."""
    return gtsam.Pose3(gtsam.Rot3.Quaternion(float(x[9]), float(x[10]), float(x[11]), float(x[12])),
                       np.asarray(x[0:3], dtype=float))


def to_bias(x) -> gtsam.imuBias.ConstantBias:
    return gtsam.imuBias.ConstantBias(np.asarray(x[6:9], dtype=float), np.asarray(x[13:16], dtype=float))


def state_vector(pose: gtsam.Pose3, v, bias: gtsam.imuBias.ConstantBias) -> np.ndarray:
    """The 16-vector ``[p, v, b_acc, q, b_gyro]`` of one keyframe."""
    q = pose.rotation().toQuaternion()
    s = 1.0 if q.w() >= 0.0 else -1.0
    b = bias.vector()
    out = np.empty(16)
    out[0:3] = pose.translation()
    out[3:6] = v
    out[6:9] = b[0:3]
    out[9:13] = (s * q.w(), s * q.x(), s * q.y(), s * q.z())
    out[13:16] = b[3:6]
    return out


def states_from_values(values: gtsam.Values, K: int) -> np.ndarray:
    """All keyframe states (K x 16) from a Values holding ``X(0..K-1), V, B``."""
    P = gtsam.utilities.extractPose3(values)  # rows: R row-major (9), t (3), in key order
    Vv = gtsam.utilities.extractVectors(values, "v")
    out = np.empty((K, 16))
    out[:, 0:3] = P[:, 9:12]
    out[:, 3:6] = Vv
    for k in range(K):
        b = values.atConstantBias(B(k)).vector()
        out[k, 6:9] = b[0:3]
        out[k, 13:16] = b[3:6]
    out[:, 9:13] = rot_to_quat(P[:, 0:9].reshape(K, 3, 3))
    return out


def _keyword_insert() -> bool:
    """Whether ``Values.insert`` takes its value by keyword (GTSAM 4.3's bindings do). Positional,
    pybind11 tries the overloads in order, converting the value for each: a ConstantBias (the 44th)
    then costs ~45 us to insert, by keyword ~9 us."""
    try:
        v = gtsam.Values()
        v.insert(0, pose3=gtsam.Pose3())
        v.insert(1, constant_bias=gtsam.imuBias.ConstantBias())
        v.insert(2, vector=np.zeros(3))
        return True
    except TypeError:
        return False


_BY_KEYWORD = _keyword_insert()


def insert_pose(values: gtsam.Values, key: int, pose: gtsam.Pose3) -> None:
    if _BY_KEYWORD:
        values.insert(key, pose3=pose)
    else:  # pragma: no cover - older bindings
        values.insert(key, pose)


def insert_vector(values: gtsam.Values, key: int, vec) -> None:
    if _BY_KEYWORD:
        values.insert(key, vector=np.asarray(vec, dtype=float))
    else:  # pragma: no cover
        values.insert(key, np.asarray(vec, dtype=float))


def insert_bias(values: gtsam.Values, key: int, bias: gtsam.imuBias.ConstantBias) -> None:
    if _BY_KEYWORD:
        values.insert(key, constant_bias=bias)
    else:  # pragma: no cover
        values.insert(key, bias)


def insert_keyframe(values: gtsam.Values, k: int, pose: gtsam.Pose3, v, bias: gtsam.imuBias.ConstantBias) -> None:
    """Insert keyframe ``k``'s ``X, V, B``."""
    insert_pose(values, X(k), pose)
    insert_vector(values, V(k), v)
    insert_bias(values, B(k), bias)


def insert_state(values: gtsam.Values, k: int, x) -> None:
    """Insert keyframe ``k``'s ``X, V, B`` from a state 16-vector."""
    insert_keyframe(values, k, to_pose(x), x[3:6], to_bias(x))


def covariance_to_error_state(R: np.ndarray, cov_X: np.ndarray) -> np.ndarray:
    """Pose3 marginal ``[omega, v_body]`` -> the ``[dp_n, dtheta]`` 6x6 of the trajectory (NEES),
    for one keyframe or a stack (``R`` ``(..., 3, 3)``, ``cov_X`` ``(..., 6, 6)``)."""
    R = np.asarray(R, dtype=float)
    T = np.zeros(R.shape[:-2] + (6, 6))
    T[..., 0:3, 3:6] = R
    T[..., 3:6, 0:3] = np.eye(3)
    return T @ cov_X @ np.swapaxes(T, -1, -2)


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

    def __len__(self) -> int:
        return self.t.size

    def subset(self, idx) -> "Measurements":
        return Measurements(*(getattr(self, f.name)[idx] for f in dataclasses.fields(self)))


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
    stats: dict
    cal_sigma: np.ndarray | None = None  # prior 1-sigma of the DVL calibration, None: not estimated
    _bias_steps: tuple | None = field(default=None, repr=False)

    @property
    def K(self) -> int:
        return self.kf_t.size

    @property
    def combined(self) -> bool:
        return self.cfg.bias_model == "random-walk"

    def preintegrate(self, k: int, bias: gtsam.imuBias.ConstantBias):
        """The IMU from keyframe ``k`` to ``k+1`` (gaps longer than ``max_imu_dt_s`` in sub-steps)."""
        pim = (gtsam.PreintegratedCombinedMeasurements if self.combined else gtsam.PreintegratedImuMeasurements)(
            self.params, bias)
        i0, i1 = self.kf_i[k], self.kf_i[k + 1]
        t, f, w = self.t_imu, self.f_b, self.w_b
        dt = (t[i0 + 1:i1 + 1] - t[i0:i1]).tolist()
        mx = self.cfg.max_imu_dt_s
        step = pim.integrateMeasurement
        for fj, wj, h in zip(f[i0:i1], w[i0:i1], dt):
            if h <= mx:
                step(fj, wj, h)
            else:
                n = int(math.ceil(h / mx))
                for _ in range(n):
                    step(fj, wj, h / n)
        return pim

    def bias_steps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(phi, sd)`` of every keyframe interval's Gauss-Markov bias step (K-1 x 6, ``[acc, gyro]``):
        ``b(k+1) = phi b(k) + w``, ``w ~ N(0, sd^2)`` -- the shared IMU model's exact discretisation
        of eqs. (15), (17)."""
        if self._bias_steps is None:
            phi = np.empty((self.K - 1, 6))
            sd = np.empty((self.K - 1, 6))
            for k, dt in enumerate(np.diff(self.kf_t)):
                pa, sa = gauss_markov_step(self.imu.t_acc_s, self.imu.accel_random_walk, float(dt))
                pg, sg = gauss_markov_step(self.imu.t_gyro_s, self.imu.gyro_random_walk, float(dt))
                phi[k] = (pa, pa, pa, pg, pg, pg)
                sd[k] = (sa, sa, sa, sg, sg, sg)
            self._bias_steps = (phi, np.maximum(sd, 1e-12))
        return self._bias_steps

    def motion_factors(self, k: int, bias_k: gtsam.imuBias.ConstantBias, bias_k1: gtsam.imuBias.ConstantBias,
                       with_bias_factor: bool = True, lin_point: gtsam.Values | None = None):
        """``(factors, pim)``: the IMU factor from keyframe ``k`` to ``k+1`` and, for Gauss-Markov
        biases, the bias factor (a linear function of the two biases, so its linear container is
        exact at any linearisation point). ``lin_point``: a Values already holding ``B(k) = bias_k``
        and ``B(k+1) = bias_k1`` (and maybe more) for the bias factor's container, instead of a new one."""
        pim = self.preintegrate(k, bias_k)
        if self.combined:
            return [gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim)], pim
        out = [gtsam.ImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), pim)]
        if not with_bias_factor:
            return out, pim
        phi, sd = (a[k] for a in self.bias_steps())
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

    def linearize(self, xk: np.ndarray, meas: Measurements | None = None, want_jac: bool = True, cal=None,
                  first_kf: int = 0):
        """``(A, b, e2, wt, dim)`` for the measurements (all by default) at keyframe states ``xk``
        (rows: keyframes ``first_kf, first_kf + 1, ...``) and DVL calibration ``cal`` (columns 0:15
        keyframe tangents, 15:21 the calibration)."""
        m = self.meas if meas is None else meas
        anchor = m.anchor - first_kf if first_kf else m.anchor
        n = len(m)
        A = np.zeros((n, 3, kern.N_COLS))
        b = np.zeros((n, 3))
        e2 = np.zeros(n)
        wt = np.zeros(n)
        dim = np.zeros(n, dtype=np.int64)
        kern.linearize(xk, self.kf_t[first_kf:], self.kf_i[first_kf:], self.t_imu, self.f_b, self.w_b, self.g,
                       self.cfg.max_imu_dt_s, anchor, m.t, m.typ, m.z, m.R, m.lever, m.Rd, m.flag, m.huber,
                       np.zeros(6) if cal is None else np.asarray(cal, dtype=float), self.cal_sigma is not None,
                       want_jac, A, b, e2, wt, dim)
        return A, b, e2, wt, dim


def _midpoints(a: np.ndarray) -> np.ndarray:
    """Each sample replaced by the mean of it and the next: the value at the middle of the
    interval it is held over. Holding the sample itself (zero-order hold) lags the motion by half
    an IMU interval, which in 3-deg roll waves is an attitude error several times the batch
    smoother's own roll/pitch 1-sigma."""
    out = np.array(a, dtype=float)
    out[:-1] = 0.5 * (out[:-1] + out[1:])
    return np.ascontiguousarray(out)


def build_problem(ds: Dataset, cfg: GraphConfig | None = None) -> Problem:
    """Keyframes, IMU, initial state and packed measurements of a dataset."""
    from vanav.filters.mekf import Events

    ds = complete_suite(ds)
    cfg = cfg or GraphConfig.from_suite(ds.suite)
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
    items, stats, _ = collect_measurements(ds, cfg.aids, cfg.use_front_end_cov, cfg.heading_gradient,
                                           t_min=kf_t[0], t_max=kf_t[-1])
    stats["initialised_from"] = source
    ev = Events(len(items))
    for i, (_, aid) in enumerate(items):
        ev.put(i, aid, 0.0)
    tm = np.array([t for t, _ in items], dtype=float)
    # anchor: the keyframe at or before the measurement (the last keyframe only for t == t_K)
    anchor = np.clip(np.searchsorted(kf_t, tm + 1e-12, side="right") - 1, 0, max(kf_t.size - 2, 0))
    sensor = np.array(ev.sensor, dtype=object)
    huber = np.array([float(cfg.huber.get(s) or 0.0) for s in ev.sensor])
    meas = Measurements(tm, anchor.astype(np.int64), ev.typ, ev.z, ev.R, ev.lever, ev.Rd, ev.flag, huber, sensor)
    init = ds.suite.initial_state or InitialStateConfig()
    g = float(gravity(ds.suite.site.latitude_rad))
    gaps = int(np.sum(np.diff(t_imu) > cfg.max_imu_dt_s))
    stats["imu_gaps_bridged"] = gaps
    stats["imu_samples"] = int(t_imu.size)
    stats["keyframes"] = int(kf_t.size)
    params = imu_params(imu, g, cfg.integration_sigma, cfg.bias_model == "random-walk")
    cal_sigma = None
    dv = ds.suite.dvl
    if (cfg.dvl_calibration == "auto" and dv is not None and np.any(meas.sensor == "dvl")
            and (dv.scale_sigma > 0 or dv.misalignment_sigma_deg > 0)):
        cal_sigma = np.array([max(dv.scale_sigma, 1e-9)] * 3 + [max(math.radians(dv.misalignment_sigma_deg), 1e-9)] * 3)
    return Problem(ds, cfg, t_imu, f_b, w_b, g, imu, params, x0.astype(float),
                   init.sigmas(), kf_i.astype(np.int64), kf_t, meas, stats, cal_sigma)


def keyframe_trajectory(prob: Problem, xk: np.ndarray, cov_X: np.ndarray, cov_V: np.ndarray, backend: str,
                        blend: bool, stats: dict, nis: dict) -> Trajectory:
    """The trajectory at the IMU rate (or the keyframes) from keyframe estimates and marginals.

    States between keyframes: the keyframe's estimate propagated by the IMU (``blend``: with the
    mismatch to the next keyframe spread over the interval, for a smoother). 1-sigma columns and
    the NEES covariance: the keyframes' marginals, interpolated linearly in time between them for a
    smoother (``blend``); held from the keyframe for an online estimate, which cannot know the next.
    """
    K = prob.K
    Rk = quat_to_rot(xk[:, 9:13])
    cov_pa = covariance_to_error_state(Rk, cov_X)
    sig_k = np.column_stack([np.sqrt(np.einsum("kii->ki", cov_pa[:, 0:3, 0:3])),
                             np.sqrt(np.einsum("kii->ki", cov_V)),
                             np.sqrt(np.einsum("kii->ki", cov_pa[:, 3:6, 3:6]))])
    if prob.cfg.output == "keyframes":
        t, x, sig, cpa = prob.kf_t.copy(), xk.copy(), sig_k, cov_pa
    else:
        n = prob.t_imu.size
        x = np.empty((n, 16))
        kf_of = np.empty(n, dtype=np.int64)
        xnext = np.vstack([xk[1:], xk[-1:]])
        kern.fill_outputs(xk, prob.kf_t, prob.kf_i, xnext, blend, prob.t_imu, prob.f_b, prob.w_b, prob.g,
                          prob.cfg.max_imu_dt_s, x, kf_of)
        t = prob.t_imu.copy()
        nxt = np.minimum(kf_of + 1, K - 1)
        span = np.where(nxt > kf_of, prob.kf_t[nxt] - prob.kf_t[kf_of], 1.0)
        a = np.clip((t - prob.kf_t[kf_of]) / span, 0.0, 1.0) if blend else np.zeros(t.size)
        cpa = (1 - a)[:, None, None] * cov_pa[kf_of] + a[:, None, None] * cov_pa[nxt]
        sig = (1 - a)[:, None] * sig_k[kf_of] + a[:, None] * sig_k[nxt]
    mode = _mode_labels(prob, t)
    return Trajectory(t, x, sig, mode, backend, cpa, prob.ds.t0_ns, stats, nis)


def _mode_labels(prob: Problem, t: np.ndarray) -> np.ndarray:
    """``tag``/``gnss``/``position`` where such an aid came within one second, else ``dvl``, else ``ins``."""
    labels = np.full(t.size, "ins", dtype=object)
    m = prob.meas
    for key in ("dvl", "position", "gnss", "tag"):  # later keys take precedence
        mine = np.array([s.startswith(key) for s in m.sensor], dtype=bool) if len(m) else np.zeros(0, bool)
        tm = m.t[mine]
        if tm.size == 0:
            continue
        j = np.searchsorted(tm, t, side="right") - 1
        recent = (j >= 0) & (t - tm[np.clip(j, 0, None)] <= 1.0)
        labels[recent] = key
    return labels.astype(str)


def nis_by_sensor(prob: Problem, e2: np.ndarray, dim: np.ndarray) -> dict:
    """Normalised residuals per sensor: ``(t, e^2, used)`` arrays (e^2 of the whitened residual)."""
    out = {}
    for name in sorted(set(prob.meas.sensor)):
        mine = (prob.meas.sensor == name) & (dim > 0)
        out[name] = (prob.meas.t[mine], e2[mine], np.ones(int(mine.sum()), dtype=bool))
    return out
