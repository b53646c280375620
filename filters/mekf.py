"""The multiplicative EKF of Volden et al. (2023), Algorithm 2: the real-time path.

INS state ``x = [p_n(3), v_n(3), b_acc(3), q(4), b_gyro(3)]``, error state
``[dp_n, dv_n, db_acc, da, db_gyro]`` with ``da = 2 x Gibbs vector`` (eq. (11)), error
dynamics A (38) and E (40) from eqs. (13)-(17), ``Ad = I + hA + (hA)^2/2``, ``Ed = hE``,
Joseph-form corrector, Gibbs reset ``q <- q (x) dq`` with normalisation, exact quaternion
propagation ``q <- expm(h T(w)) q``. Measurements (28) are the aids of :mod:`vanav.models`,
stacked into one update per IMU sample in the order given. Where Algorithm 2 leaves the
ordering open vanav follows MSS ``ins_mekf_psi.m`` (Aug. 2022): see :mod:`vanav.filters._core`.

Process noise: ``Qd`` is the 12x12 discrete noise of eq. (34)'s ``w`` (accel, accel bias, gyro,
gyro bias) and enters as ``Ed Qd Ed'``. From the suite's continuous densities vanav sets
``Qd = Q / h`` per step, so that ``Ed Qd Ed' = h E Q E'`` -- the first-order discretisation of
the continuous noise (the paper's "Qd = hQ" together with ``Ed = hE`` would scale it by h^2
and make the covariance far too small).

Dropout (Section 2.5.4): without an absolute aid (tag pose, GNSS, position fix) for longer
than ``dropout_after_s`` and with a DVL, position is dead-reckoned from the held DVL body
velocity rotated by the gyro-driven attitude (lines 24-26). The paper leaves the covariance
unpropagated there and resets it to P0 at the first absolute measurement after the dropout
(line 7): ``dead_reckoning="freeze"``. vanav's default, ``"propagate"``, propagates an
honest dead-reckoning covariance instead (held-velocity error, attitude and gyro-bias
errors), so no reset is needed and the uncertainty stays consistent through the dropout, and
makes good the held velocity's lag at each ping (the interval since the last one integrated by
the trapezoid rule on the two pings), which the paper's hold accumulates while the vehicle
accelerates.
Without DVL data the filter is an ordinary INS that propagates its covariance between fixes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vanav.earth import gravity
from vanav.errors import InputError
from vanav.measurements import AID_STREAMS, MODES, SENSORS, Events
from vanav.models import ImuModel, NavState
from vanav.models.dvl import calibration_sigmas as dvl_calibration_sigmas
from vanav.runstats import NisLog
from vanav.stats import chi2_ppf
from vanav.suite import InitialStateConfig, Suite, check_settings, extension_table

from vanav.filters import _core as core

__all__ = ["Mekf", "MekfConfig", "MODE_NAMES"]

#: the compiled core's mode codes (``S_MODE``) as the trajectory's labels of :data:`vanav.measurements.MODES`
MODE_NAMES = ("ins", "dead-reckoning")
assert set(MODE_NAMES) <= set(MODES)
_DR = {"off": core.DR_OFF, "propagate": core.DR_PROPAGATE, "freeze": core.DR_FREEZE,
       "constant-acceleration": core.DR_CONST_ACCEL}


@dataclass(frozen=True)
class MekfConfig:
    """Filter settings: the ``[mekf]`` section of suite.toml (a vanav extension).

    Every field is documented once, in the ``[mekf]`` table of the README (a test holds the
    table and these fields to the same names and defaults). Values are checked here.
    """

    dropout_after_s: float = 1.0
    dead_reckoning: str = "propagate"
    reset_on_recovery: bool | None = None
    dr_accel_psd: float | None = None  # the held velocity's random walk (None: see hold_psd)
    dr_max_gyro_bias_sigma: float = 0.001
    bias_decay: bool = True
    gates: dict = field(default_factory=dict)
    gravity_aid: str = "never"  # the paper's "with-absolute" adds nothing at its sigma (benchmarks/README.md)
    gravity_sigma: float = 0.05
    heading_gradient: str = "exact"
    use_front_end_cov: bool = True
    aids: tuple = ("dvl", "tags")
    max_imu_dt_s: float = 0.05
    gap_accel_psd: float = 0.2
    gap_gyro_psd: float = 0.003
    late_window_s: float = 0.2
    nis_window: int = 1000
    record_nis: bool = False

    def __post_init__(self):
        check_settings("mekf", self, {"dropout_after_s": (0.0, 1e6), "dr_accel_psd": (0.0, 1e3), "dr_max_gyro_bias_sigma": (1e-9, 10.0), "gravity_sigma": (0.0, 10.0),
                                      "max_imu_dt_s": (0.0, 10.0), "late_window_s": (0.0, 3600.0),
                                      "gap_accel_psd": (0.0, 1e3), "gap_gyro_psd": (0.0, 10.0),
                                      "nis_window": (1, 10_000_000)},
                       positive=("gravity_sigma", "max_imu_dt_s", "dr_max_gyro_bias_sigma"))
        if self.dead_reckoning not in _DR:
            raise InputError(f"[mekf] dead_reckoning: {self.dead_reckoning!r} is not one of {', '.join(_DR)}")
        if self.gravity_aid not in ("with-absolute", "always", "never"):
            raise InputError(f"[mekf] gravity_aid: {self.gravity_aid!r} is not with-absolute, always or never")
        if self.heading_gradient not in ("exact", "paper"):
            raise InputError(f"[mekf] heading_gradient: {self.heading_gradient!r} is not exact or paper")
        if not isinstance(self.gates, dict):
            raise InputError(f"[mekf] gates: {self.gates!r} is not a table of probabilities per sensor (e.g. {{ dvl = 0.999 }})")
        for k, p in self.gates.items():
            if k not in SENSORS:
                raise InputError(f"[mekf] gates.{k}: not a sensor (one of {', '.join(SENSORS)})")
            if p is None:
                continue
            try:
                ok = not isinstance(p, bool) and 0.0 < float(p) < 1.0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise InputError(f"[mekf] gates.{k}: {p!r} is not a probability in (0, 1)")
            if float(p) < 0.5:  # read as a false-alarm rate it refuses nearly every sample
                raise InputError(f"[mekf] gates.{k}: {p!r} would refuse {100 * (1 - float(p)):.0f} % of consistent samples; "
                                 f"the gate is the probability that one passes (e.g. 0.999)")
        unknown = set(self.aids) - set(AID_STREAMS)
        if unknown:
            raise InputError(f"[mekf] aids: unknown stream(s) {', '.join(sorted(unknown))}")

    @classmethod
    def paper(cls, **changes) -> "MekfConfig":
        """The paper's filter: frozen dead-reckoning covariance with reset, eq. (27), the gravity
        reference stacked with the absolute aids, bias estimates held between updates (as MSS
        holds them), no gates."""
        base = dict(dead_reckoning="freeze", reset_on_recovery=True, heading_gradient="paper", use_front_end_cov=False,
                    gravity_aid="with-absolute", bias_decay=False)
        base.update(changes)
        return cls(**base)

    @classmethod
    def from_suite(cls, suite: Suite) -> "MekfConfig":
        return cls(**extension_table(suite, "mekf", cls))

    @property
    def hold_psd(self) -> float:
        """``dr_accel_psd`` in effect: unset, 0 for ``"propagate"`` (whose hold makes its lag good
        at each ping) and 0.003 for the dead reckonings that do not."""
        if self.dr_accel_psd is not None:
            return float(self.dr_accel_psd)
        return 0.0 if self.dead_reckoning == "propagate" else 0.003

    @property
    def resets(self) -> bool:
        return self.dead_reckoning == "freeze" if self.reset_on_recovery is None else bool(self.reset_on_recovery)

    def cfg_array(self, t_acc_s: float, t_gyro_s: float, g: float, q_is_psd: bool,
                  dvl_calibration: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """The compiled core's settings; ``dvl_calibration``: the DVL's unestimated scale and
        misalignment 1-sigma (``[dvl] scale_sigma``, ``misalignment_sigma_deg`` in radians)."""
        cfg = np.zeros(core.N_CFG)
        cfg[core.C_DVL_SCALE_VAR] = float(dvl_calibration[0]) ** 2
        cfg[core.C_DVL_MIS_VAR] = float(dvl_calibration[1]) ** 2
        cfg[core.C_DROPOUT_AFTER] = self.dropout_after_s
        cfg[core.C_DR_MODE] = _DR[self.dead_reckoning]
        cfg[core.C_RESET] = 1.0 if self.resets else 0.0
        cfg[core.C_DR_ACCEL_PSD] = self.hold_psd
        cfg[core.C_DR_MAX_BG_VAR] = self.dr_max_gyro_bias_sigma ** 2
        cfg[core.C_BIAS_DECAY] = 1.0 if self.bias_decay else 0.0
        cfg[core.C_Q_IS_PSD] = 1.0 if q_is_psd else 0.0
        cfg[core.C_T_ACC] = t_acc_s
        cfg[core.C_T_GYRO] = t_gyro_s
        cfg[core.C_G] = g
        return cfg

    @staticmethod
    def mark_diagonal(cfg: np.ndarray, Q: np.ndarray) -> np.ndarray:
        cfg[core.C_Q_DIAG] = 1.0 if np.count_nonzero(Q - np.diag(np.diag(Q))) == 0 else 0.0
        return cfg

    def gap_noise(self, Q: np.ndarray, is_psd: bool, h: float = 1.0) -> np.ndarray:
        """The process noise of a step that bridges an IMU gap: ``Q`` plus the PSDs of the specific
        force and rate the held sample does not measure (``gap_accel_psd``, ``gap_gyro_psd``), as
        a PSD, or for a discrete ``Q`` (``is_psd`` False) per step of length ``h``."""
        out = np.array(Q, dtype=float, copy=True)
        k = 1.0 if is_psd else 1.0 / h
        out[0:3, 0:3] += np.eye(3) * self.gap_accel_psd * k
        out[6:9, 6:9] += np.eye(3) * self.gap_gyro_psd * k
        return out

    def gate_threshold(self, sensor: str, dim: int) -> float:
        p = self.gates.get(sensor)
        return 0.0 if p is None else chi2_ppf(float(p), dim)  # 0: no gate (p >= 0.5 is checked: never 0 here)


def initial_covariance(init: InitialStateConfig | None) -> np.ndarray:
    """P0 (15x15, diagonal) from ``[initial_state]`` sigmas (the defaults without it)."""
    return np.diag((init or InitialStateConfig()).sigmas() ** 2)


_NO_EVENTS = Events(0)  # a sample without aids (most of them): nothing to pack
_NO_ARGS = _NO_EVENTS.args()


class Mekf:
    """The MEKF for streaming use: one :meth:`step` per IMU sample.

    ``Mekf(x0, P0, Qd, t_acc_s, t_gyro_s, latitude_rad)`` (the public constructor); ``x0`` in the
    order of Algorithm 2, ``P0`` 15x15, ``Qd`` 12x12 discrete (or ``Q_psd`` continuous, then
    ``Qd = Q/h`` per step). IMU samples passed to :meth:`step` are body-frame (FRD).
    After each step ``p, v, b_acc, q, b_gyro, P`` hold the prediction for the next sample
    and ``posterior_x`` / ``posterior_P`` the estimate at the sample just processed.
    """

    def __init__(self, x0, P0, Qd=None, t_acc_s: float = 1000.0, t_gyro_s: float = 1000.0,
                 latitude_rad: float = math.radians(63.4396), config: MekfConfig | None = None,
                 Q_psd=None, t0: float = 0.0, dvl_calibration: tuple[float, float] = (0.0, 0.0)):
        if (Qd is None) == (Q_psd is None):
            raise ValueError("Mekf: give exactly one of Qd (discrete) or Q_psd (continuous)")
        self.x = np.array(x0, dtype=float).reshape(16)
        self.x[9:13] /= np.linalg.norm(self.x[9:13])
        self.P = np.array(P0, dtype=float).reshape(15, 15).copy()
        self.P0 = self.P.copy()
        self.Q = np.array(Qd if Qd is not None else Q_psd, dtype=float).reshape(12, 12)
        self.config = config or MekfConfig()
        self.g = float(gravity(latitude_rad))
        self.cfg = MekfConfig.mark_diagonal(self.config.cfg_array(t_acc_s, t_gyro_s, self.g, Q_psd is not None,
                                                                  dvl_calibration), self.Q)
        self.t = float(t0)
        self.vhold = np.zeros(core.N_HOLD)
        self.st = np.zeros(core.N_ST)
        self.st[core.S_LAST_ABS] = self.t
        self.posterior_x = self.x.copy()
        self.posterior_P = self.P.copy()
        self._ws = core.workspace()
        self.counts = {"imu_nonfinite": 0, "imu_bad_interval": 0, "imu_gap_bridged": 0}
        self.rejected: dict[str, int] = {}
        self.nis = NisLog(self.config.nis_window, self.config.record_nis)
        self._last_f = np.zeros(3)
        self._last_w = np.zeros(3)
        self._have_sample = False

    @classmethod
    def from_suite(cls, suite: Suite, x0, P0=None, config: MekfConfig | None = None, t0: float = 0.0) -> "Mekf":
        """From the suite's IMU densities (continuous, ``Qd = Q/h``) and ``[initial_state]`` sigmas."""
        imu = ImuModel.from_config(suite.imu)
        P0 = initial_covariance(suite.initial_state) if P0 is None else P0
        return cls(x0, P0, t_acc_s=imu.t_acc_s, t_gyro_s=imu.t_gyro_s, latitude_rad=suite.site.latitude_rad,
                   config=config or MekfConfig.from_suite(suite), Q_psd=imu.Q_continuous(), t0=t0,
                   dvl_calibration=dvl_calibration_sigmas(suite))

    # -- state ---------------------------------------------------------------------------
    p = property(lambda self: self.x[0:3])
    v = property(lambda self: self.x[3:6])
    b_acc = property(lambda self: self.x[6:9])
    q = property(lambda self: self.x[9:13])
    b_gyro = property(lambda self: self.x[13:16])

    @property
    def mode(self) -> str:
        return MODE_NAMES[int(self.st[core.S_MODE])]

    @property
    def state(self) -> NavState:
        return NavState.from_vector(self.x)

    def heading_bias(self) -> np.ndarray:
        """What the trust time needs beyond the position and attitude covariance, at the filter's
        present state (as a replay records it for every sample; :mod:`vanav.integrity`)."""
        out = np.empty((1, core.N_HB))
        core.record_heading_bias(out, 0, self.t, self.x, self.P, self.st, self.cfg, core.workspace()[1])
        return out[0]

    def integrity(self, model, config) -> tuple[float, float, bool]:
        """``(hpl95_m, trust_s, alert)`` of the present estimate (a :class:`~vanav.integrity.DriftModel`
        and an :class:`~vanav.integrity.IntegrityConfig`)."""
        from vanav.trajectory import Trajectory

        P = self.P
        idx = np.r_[0:3, 9:12]
        one = Trajectory(np.array([self.t]), self.x[None].copy(), np.full((1, 9), np.nan), np.array(["live"]), "mekf",
                         P[np.ix_(idx, idx)][None], heading_bias=self.heading_bias()[None])
        trust, alert = one.predict_integrity(model, config)
        return float(one.hpl95[0]), float(trust[0]), bool(alert[0])

    @property
    def n_resets(self) -> int:
        return int(self.st[core.S_N_RESETS])

    @property
    def n_repairs(self) -> int:
        return int(self.st[core.S_N_REPAIRS])

    # -- Algorithm 2 ---------------------------------------------------------------------
    def step(self, f_imu, w_imu, h: float, aids=()) -> None:
        """One pass of Algorithm 2: the aids of this instant stacked into one update, then
        the prediction over ``h`` to the next IMU sample.

        A non-finite IMU sample is replaced by the last good one (and counted); ``h <= 0``
        skips the step (counted); ``h > max_imu_dt_s`` is bridged in sub-steps (counted).
        """
        f = np.asarray(f_imu, dtype=float)
        w = np.asarray(w_imu, dtype=float)
        finite = np.isfinite(f).all() and np.isfinite(w).all()
        if not aids and finite and 0.0 < h <= self.config.max_imu_dt_s:  # most samples: the prediction alone
            self._last_f, self._last_w, self._have_sample = f, w, True
            core.step_core(self.x, self.P, self.P0, self.vhold, self.st, self.t, f, w, h, self.Q, self.cfg,
                           *_NO_ARGS, 0, 0, _NO_EVENTS.nis, _NO_EVENTS.status, self.posterior_x, self.posterior_P,
                           *self._ws)
            self.t += h
            return
        if not finite:
            self.counts["imu_nonfinite"] += 1
            if not self._have_sample:
                self.t += h if math.isfinite(h) and h > 0 else 0.0
                return
            f, w = self._last_f, self._last_w
        else:
            self._last_f, self._last_w, self._have_sample = f, w, True
        if not (math.isfinite(h) and h > 0.0):
            self.counts["imu_bad_interval"] += 1
            return
        aids = list(aids)
        ev = Events.pack(aids, [self.config.gate_threshold(a.name, a.dim) for a in aids]) if aids else _NO_EVENTS
        nsub = 1
        if h > self.config.max_imu_dt_s:
            nsub = int(math.ceil(h / self.config.max_imu_dt_s))
            self.counts["imu_gap_bridged"] += 1
        hs = h / nsub
        Q = self.Q if nsub == 1 else self.config.gap_noise(self.Q, self.cfg[core.C_Q_IS_PSD] == 1.0, hs)
        xp, Pp = self.posterior_x, self.posterior_P
        core.step_core(self.x, self.P, self.P0, self.vhold, self.st, self.t, f, w, hs, Q, self.cfg,
                       *ev.args(), 0, len(aids), ev.nis, ev.status, xp, Pp, *self._ws)
        for s in range(1, nsub):
            core.step_core(self.x, self.P, self.P0, self.vhold, self.st, self.t + s * hs, f, w, hs, Q, self.cfg,
                           *ev.args(), 0, 0, ev.nis, ev.status, np.empty(16), np.empty((15, 15)), *self._ws)
        for i, aid in enumerate(aids):
            if ev.status[i] == core.EV_GATED:
                self.rejected[aid.name] = self.rejected.get(aid.name, 0) + 1
            if ev.status[i] in (core.EV_ACCEPTED, core.EV_GATED):
                self.nis.add(self.t, aid.name, float(ev.nis[i]), ev.status[i] == core.EV_ACCEPTED, aid.dim)
        self.t += h
