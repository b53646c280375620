"""Navigation integrity: how far the horizontal position may be trusted.

``hpl95_m`` -- the horizontal protection level at 95 % -- is the radius that the horizontal
position error stays inside with 95 % probability when the error is the zero-mean Gaussian that
the estimate's covariance describes. For a horizontal covariance ``C`` with eigenvalues
``l1 >= l2`` it is ``sqrt(l1) g(l2 / l1)``, where ``g(rho)`` solves

    P(z1^2 + rho z2^2 <= g^2) = 0.95,   z1, z2 independent standard normal,

from ``g(0) = 1.960`` (all the uncertainty along one axis) to ``g(1) = sqrt(-2 ln 0.05) = 2.448``
(a circular error). ``g`` is tabulated once per probability from the exact one-dimensional
integral ``P = int phi(z2) erf(sqrt((g^2 - rho z2^2) / 2)) dz2`` and interpolated.

The bound is exactly as honest as the covariance: the modelled faults that vanav carries in it
are the DVL's residual calibration (a consider term, ``[dvl] scale_sigma``,
``misalignment_sigma_deg``) and the gated outliers (never fused); an undetected fault beyond
them is not bounded. ``vanav eval`` reports how often the true error exceeded the bound (5 % is
honest; 0 % is a bound too loose to steer by).

``trust_s`` -- the trust time -- is the predicted time from now until ``hpl95_m`` would exceed
``[integrity] limit_m`` if no absolute aid (tag pose, position fix) arrived: the horizontal
covariance carried forward by the dead-reckoning error model (:class:`DriftModel`) at the
present velocity, with the DVL keeping its lock. ``alert`` is raised while ``hpl95_m`` exceeds
the limit (``trust_s`` is then 0) or is unknown; ``trust_s`` is ``inf`` when the limit is not
reached within ``[integrity] horizon_s``. The prediction at horizon ``T`` (``u`` the direction of travel, ``n``
the one to its right, ``v`` the speed, ``tau`` the time since the last absolute aid)::

    C(T) = C_h + q_p T I + T K1 + T^2 K2 + v^2 var(a) n n' + v (c n' + n c'),
    a = int_0^T dpsi dt,   var(a) = T^2 P_pp - T^3 P_pb + T^4 P_bb / 4 + q_g T^3 / 3 + q_b T^5 / 20,
    c = cov(dp_h, a) = T P_hp - T^2 P_hb / 2,

from ``dp' = dpsi (z x v_n)`` and ``dpsi' = -beta - n_g`` (``dpsi`` the heading error, ``beta``
the error of the heading-rate bias): ``q_p = sigma^2 dt + q_h dt^2 / 3`` the DVL's white
velocity error integrated over its ping interval ``dt`` (and, for an estimator that holds the
velocity between pings, the held velocity's random walk ``q_h``, the MEKF's ``[mekf]
dr_accel_psd``), ``T K1 + T^2 K2`` the growth of the DVL's residual scale and misalignment
error (:func:`consider_terms`), ``q_g``, ``q_b`` the gyro's angle and bias random walks. The
heading-bias covariances come from the estimator when it carries them (the MEKF), else the
bias's steady-state variance without correlation.

The present velocity is a poor guide where the vehicle is about to change it: leaving a dock
at a crawl and speeding up five-fold, the trust time at the present velocity is about twice the time
the error's bound really takes. Where the planned motion is known (the autopilot's route and
speed set-points: a :class:`Plan`, ``vanav run --plan``), :func:`trust_time_along` carries the
same error model along it instead, step by step: the heading error's lever is the planned
velocity, the DVL calibration's sensitivities ``D``, ``M`` grow along the planned path (and
correlate with those of the path travelled so far), and the attitude turns by the plan's
heading changes. With a plan of the present velocity held it is the closed form above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit

from vanav.errors import InputError

__all__ = ["horizontal_radius", "hpl95", "IntegrityConfig", "DriftModel", "PRESETS", "trust_time", "consider_terms", "Plan",
           "read_plan", "write_plan", "trust_time_along"]

#: named limits at 95 %: DNV's requirement for port operations, IMO's levels C and D (A.915(22))
PRESETS = {"dnv": 1.0, "imo-c": 1.0, "imo-d": 0.1}

_GRID = 257  # points of rho in [0, 1]: linear interpolation to ~2e-6 relative


def _cdf(g: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """``P(z1^2 + rho z2^2 <= g^2)`` for each pair. Where ``g^2 - rho z2^2`` turns negative inside
    the integration range (``rho`` above ~0.04) the variable is ``z2 = (g / sqrt(rho)) sin(phi)``,
    which keeps the integrand smooth; below, the plain integral over [-9, 9] has no such point."""
    from scipy.special import erf

    out = np.empty_like(g)
    small = rho < 0.04
    if np.any(small):
        z = np.linspace(-9.0, 9.0, 4001)
        w = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) * (z[1] - z[0])
        gs, rs = g[small, None], rho[small, None]
        out[small] = np.sum(w * erf(np.sqrt(0.5 * np.maximum(gs**2 - rs * z**2, 0.0))), axis=1)
    if np.any(~small):
        x, wx = np.polynomial.legendre.leggauss(160)
        phi, wphi = 0.5 * math.pi * x, 0.5 * math.pi * wx
        gs, sr = g[~small, None], np.sqrt(rho[~small, None])
        z2 = gs * np.sin(phi) / sr
        dens = np.exp(-0.5 * z2 * z2) / math.sqrt(2.0 * math.pi)
        out[~small] = np.sum(wphi * dens * erf(gs * np.cos(phi) / math.sqrt(2.0)) * gs * np.cos(phi) / sr, axis=1)
    return out


@lru_cache(maxsize=8)
def _table(p: float) -> np.ndarray:
    """``g(rho)`` on an even grid of ``rho`` in [0, 1] for probability ``p`` (regula falsi,
    Illinois variant, between the bounds of one axis and of a circle)."""
    rho = np.linspace(0.0, 1.0, _GRID)
    lo, hi = np.full(_GRID, 0.5), np.full(_GRID, 6.0)
    flo, fhi = _cdf(lo, rho) - p, _cdf(hi, rho) - p
    side = np.zeros(_GRID)
    for _ in range(40):
        g = (lo * fhi - hi * flo) / (fhi - flo)
        f = _cdf(g, rho) - p
        if np.max(np.abs(f)) < 1e-13:
            break
        up = f > 0.0
        hi, fhi = np.where(up, g, hi), np.where(up, f, fhi)
        lo, flo = np.where(up, lo, g), np.where(up, flo, f)
        flo = np.where(up & (side == 1), 0.5 * flo, flo)  # Illinois: halve the stale end
        fhi = np.where(~up & (side == -1), 0.5 * fhi, fhi)
        side = np.where(up, 1, -1)
    return g


def horizontal_radius(C: np.ndarray, p: float = 0.95) -> np.ndarray:
    """The radius that a zero-mean Gaussian horizontal error of covariance ``C`` (``(..., 2, 2)``,
    north and east) stays inside with probability ``p``; NaN where ``C`` is not finite."""
    C = np.asarray(C, dtype=float)
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability {p!r} must lie in (0, 1)")
    a, b, d = C[..., 0, 0], 0.5 * (C[..., 0, 1] + C[..., 1, 0]), C[..., 1, 1]
    with np.errstate(invalid="ignore"):
        half, mean = 0.5 * (a - d), 0.5 * (a + d)
        root = np.sqrt(half * half + b * b)
        l1 = np.maximum(mean + root, 0.0)
        l2 = np.clip(mean - root, 0.0, None)
        rho = np.where(l1 > 0.0, l2 / np.where(l1 > 0.0, l1, 1.0), 1.0)
        r = np.sqrt(l1) * np.interp(rho, np.linspace(0.0, 1.0, _GRID), _table(float(p)))
    return np.where(np.isfinite(a) & np.isfinite(b) & np.isfinite(d), r, np.nan)


def hpl95(C: np.ndarray) -> np.ndarray:
    """``hpl95_m``: :func:`horizontal_radius` at 95 %."""
    return horizontal_radius(C, 0.95)


@dataclass(frozen=True)
class IntegrityConfig:
    """``[integrity]`` (vanav extension): the horizontal limit the trust time and the alert refer
    to, as a number or a named ``preset`` (:data:`PRESETS`), and how far ahead to predict."""

    limit_m: float = 1.0  # hpl95_m above this raises the alert
    preset: str = ""  # "dnv", "imo-c" or "imo-d": its limit
    horizon_s: float = 3600.0  # trust_s beyond it is inf

    def __post_init__(self):
        if self.preset:  # made in Python too: the preset's limit, not the default's
            object.__setattr__(self, "limit_m", _preset_limit(self.preset, self.limit_m, self.limit_m != 1.0))

    @classmethod
    def from_suite(cls, suite) -> "IntegrityConfig":
        from vanav.suite import check_settings, extension_table

        table = extension_table(suite, "integrity", cls)
        preset = table.pop("preset", "")
        cfg = cls(**table)  # the numbers checked first, then the preset applied to them
        check_settings("integrity", cfg, {"limit_m": (1e-3, 1e5), "horizon_s": (1.0, 1e7)})
        if preset != "":  # only the table shows whether limit_m was given
            cfg = cls(_preset_limit(preset, table.get("limit_m"), "limit_m" in table), preset, cfg.horizon_s)
        return cfg


def _preset_limit(preset, limit_m, given: bool) -> float:
    """The limit of a named preset; a limit given beside it must be the preset's."""
    if not isinstance(preset, str) or preset not in PRESETS:
        raise InputError(f"[integrity] preset: {preset!r} is not one of {', '.join(PRESETS)}")
    if given and limit_m != PRESETS[preset]:
        raise InputError(f"[integrity] limit_m: {limit_m!r} disagrees with preset {preset!r} "
                         f"({PRESETS[preset]:g} m); give one of the two")
    return PRESETS[preset]


def describe(suite) -> list[tuple[str, str, str]]:
    """``([integrity] key, value, where it came from)`` rows of the effective settings, for
    :func:`vanav.suite.describe_suite` (the limit a preset gives named as such)."""
    src = suite.source or "given in Python"
    raw = suite.extra.get("integrity", {})
    given = raw if isinstance(raw, dict) else {}
    cfg = IntegrityConfig.from_suite(suite)
    rows = []
    for name in ("limit_m", "preset", "horizon_s"):
        v = getattr(cfg, name)
        origin = src if name in given else (f"preset {cfg.preset!r}" if name == "limit_m" and cfg.preset else "default")
        rows.append((f"[integrity] {name}", repr(v) if isinstance(v, str) else str(v), origin))
    return rows


@dataclass(frozen=True)
class DriftModel:
    """How the horizontal error grows in DVL dead reckoning (the terms of ``C(T)`` above)."""

    q_pos: float  # [m^2/s] per horizontal axis: the DVL's white velocity error integrated
    scale_var: float  # DVL residual scale factor variance
    mis_var: float  # [rad^2] DVL residual misalignment variance
    q_heading: float  # [rad^2/s] gyro angle random walk
    q_bias: float  # [rad^2/s^3] gyro bias random walk
    bias_var: float  # [rad^2/s^2] the heading-rate bias variance where the estimate carries none

    @classmethod
    def from_suite(cls, suite, dvl_interval_s: float, dvl_var: float | None = None, hold_psd: float = 0.0) -> "DriftModel":
        """From the suite's ``[imu]`` and ``[dvl]``, the DVL's ping interval, (when the data
        report one) its typical velocity variance per axis, and the held velocity's random walk
        [m^2/s^3] of an estimator that holds it between pings."""
        from vanav.models.dvl import calibration_sigmas

        imu = suite.imu
        sv = (suite.dvl.sigma_m_s ** 2 if suite.dvl is not None else 0.01 ** 2) if dvl_var is None else dvl_var
        scale, mis = calibration_sigmas(suite)
        q_b = imu.gyro_random_walk ** 2
        dt = float(dvl_interval_s)
        return cls(float(sv) * dt + float(hold_psd) * dt * dt / 3.0, scale * scale, mis * mis, imu.gyro_noise_density ** 2, q_b,
                   q_b * imu.t_gyro_s / 2.0)

    @classmethod
    def from_dataset(cls, ds, hold_psd: float = 0.0) -> "DriftModel":
        """:meth:`from_suite` with the ping interval (median spacing of valid samples) and the
        median reported horizontal variance of the dataset's DVL stream."""
        interval, var = 0.125, None
        d = ds.dvl
        if d is not None and len(d) > 1:
            ok = d["valid"] > 0.5 if "valid" in d.columns else np.ones(len(d), bool)
            t = d.t[ok]
            if t.size > 1:
                interval = float(np.median(np.diff(t)))
            if ds.suite.dvl is not None and ds.suite.dvl.covariance == "report" and "cov_vx_vx" in d.columns:
                c = 0.5 * (d["cov_vx_vx"][ok] + d["cov_vy_vy"][ok])
                c = c[np.isfinite(c) & (c > 0)]
                if c.size:
                    var = float(np.median(c))
        return cls.from_suite(ds.suite, interval, var, hold_psd)


def consider_terms(R, v_n, model: DriftModel, since_s, rate=None) -> tuple[np.ndarray, np.ndarray]:
    """The DVL calibration's share of ``C(T)``, ``T K1 + T^2 K2`` (horizontal, ``(n, 2, 2)``
    each): ``K2 = s^2 R diag(v_b^2) R' + m^2 (|v|^2 I - v v')`` at the present velocity, ``K1``
    the estimator's present rate of its consider term (the MEKF's, along the path it travelled:
    ``rate`` rows ``n-n, n-e, e-e``) or, without it, ``2 tau K2`` (a straight path since the last
    absolute aid, ``tau = since_s``)."""
    R = np.asarray(R, dtype=float)
    v = np.asarray(v_n, dtype=float)
    vb = np.einsum("nji,nj->ni", R, v)
    K = model.scale_var * np.einsum("nik,nk,njk->nij", R, vb * vb, R)
    K += model.mis_var * (np.einsum("ni,ni->n", v, v)[:, None, None] * np.eye(3) - v[:, :, None] * v[:, None, :])
    K2 = K[:, 0:2, 0:2]
    if rate is None:
        K1 = 2.0 * np.nan_to_num(np.asarray(since_s, dtype=float), nan=0.0)[:, None, None] * K2
    else:
        r = np.asarray(rate, dtype=float)
        K1 = np.stack([np.stack([r[:, 0], r[:, 1]], -1), np.stack([r[:, 1], r[:, 2]], -1)], -2)
    return K1, K2


def _predicted(T, C0, u, speed, heading, model, K1, K2):
    """``C(T)`` (``(n, 2, 2)``) for one horizon ``T`` per row (``heading``: var_psi, var_beta,
    cov(psi, beta), cov(p_h, psi) (2), cov(p_h, beta) (2))."""
    vpsi, vb, cpb, chp, chb = heading[:, 0], heading[:, 1], heading[:, 2], heading[:, 3:5], heading[:, 5:7]
    n = np.column_stack([-u[:, 1], u[:, 0]])
    v2 = speed * speed
    T2 = T * T
    var_a = T2 * vpsi - T2 * T * cpb + 0.25 * T2 * T2 * vb + model.q_heading * T2 * T / 3.0 + model.q_bias * T2 * T2 * T / 20.0
    c = T[:, None] * chp - 0.5 * T2[:, None] * chb
    C = C0 + (model.q_pos * T)[:, None, None] * np.eye(2) + T[:, None, None] * K1 + T2[:, None, None] * K2
    C = C + (v2 * var_a)[:, None, None] * (n[:, :, None] * n[:, None, :])
    cn = speed[:, None, None] * (c[:, :, None] * n[:, None, :])
    return C + cn + np.swapaxes(cn, 1, 2)


def _heading_terms(heading, n: int, model: DriftModel) -> np.ndarray:
    """``heading`` as ``(n, 7)`` (:func:`_predicted`'s), a copy, with the model's steady-state
    bias variance and no correlation where the estimator carries no bias (NaN)."""
    hd = np.array(heading, dtype=float).reshape(n, 7)
    nob = ~np.isfinite(hd[:, 1])
    hd[nob, 1], hd[nob, 2], hd[nob, 5:7] = model.bias_var, 0.0, 0.0
    return hd


def trust_time(C_h, v_h, heading, K1, K2, model: DriftModel, limit_m: float, horizon_s: float = 3600.0) -> np.ndarray:
    """``trust_s`` per row: the smallest ``T`` at which ``hpl95`` of the predicted ``C(T)``
    reaches ``limit_m``; 0 where it already does, ``inf`` where it does not within
    ``horizon_s``, NaN where the covariance is not finite. ``C_h``: ``(n, 2, 2)``; ``v_h``:
    ``(n, 2)`` north-east velocity; ``heading``: ``(n, 7)`` as :func:`_predicted` takes it
    (NaN bias entries: the model's steady-state variance, no correlation); ``K1``, ``K2``: the
    calibration's terms (:func:`consider_terms`). Bisection on ``log T`` (the growth is
    monotone), to 0.1 %."""
    C0 = np.asarray(C_h, dtype=float)
    v = np.asarray(v_h, dtype=float)
    nrow = C0.shape[0]
    hd = _heading_terms(heading, nrow, model)
    speed = np.hypot(v[:, 0], v[:, 1])
    u = np.where(speed[:, None] > 1e-9, v / np.where(speed > 1e-9, speed, 1.0)[:, None], [1.0, 0.0])
    good = (np.isfinite(C0).all(axis=(1, 2)) & np.isfinite(hd).all(axis=1) & np.isfinite(speed)
            & np.isfinite(K1).all(axis=(1, 2)) & np.isfinite(K2).all(axis=(1, 2)))
    C0, hd, speed, u, K1, K2 = (np.where(good.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0)
                                for a in (C0, hd, speed, u, np.asarray(K1, float), np.asarray(K2, float)))

    def above(T):
        return hpl95(_predicted(T, C0, u, speed, hd, model, K1, K2)) >= limit_m

    out = np.full(nrow, np.inf)
    now = hpl95(C0) > limit_m  # as the alert
    out[now] = 0.0
    todo = ~now & above(np.full(nrow, float(horizon_s)))
    lo, hi = np.full(nrow, -3.0), np.full(nrow, math.log10(horizon_s))  # log10 T: from 1 ms
    for _ in range(16):
        mid = 0.5 * (lo + hi)
        up = above(10.0 ** mid)
        hi, lo = np.where(up, mid, hi), np.where(up, lo, mid)
    out[todo] = 10.0 ** hi[todo]
    out[~good] = np.nan
    return out


# -- the trust time along a planned route ----------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """The motion the vehicle is to make: its planned north-east velocity ``v_ne`` (``(m, 2)``,
    m/s) and heading ``yaw`` (rad, from north towards east) at times ``t`` (s, the mission's
    clock, increasing). Between the rows it is interpolated linearly; before the first and after
    the last the end rows hold. A route an autopilot follows (its legs and speed set-points)
    gives it; :func:`read_plan` reads it from a file."""

    t: np.ndarray
    v_ne: np.ndarray
    yaw: np.ndarray

    def __post_init__(self):
        try:
            t = np.asarray(self.t, dtype=float)
            v = np.asarray(self.v_ne, dtype=float)
            yaw = np.asarray(self.yaw, dtype=float)
        except (TypeError, ValueError) as e:
            raise InputError(f"plan: t, v_ne and yaw must be numbers ({e})") from None
        if v.ndim == 1 and v.size == 2:
            v = v.reshape(1, 2)
        yaw = yaw.reshape(-1) if yaw.ndim <= 1 else yaw
        if t.ndim != 1 or t.size < 1 or v.ndim != 2 or v.shape != (t.size, 2) or yaw.shape != t.shape:
            raise InputError(f"plan: t (n), v_ne (n x 2) and yaw (n) must have one row per time (got {t.shape}, {v.shape}, "
                             f"{yaw.shape})")
        if not (np.isfinite(t).all() and np.isfinite(v).all() and np.isfinite(yaw).all()):
            raise InputError("plan: non-finite values")
        if np.any(np.diff(t) <= 0.0):
            raise InputError(f"plan: times must increase (row {int(np.flatnonzero(np.diff(t) <= 0.0)[0]) + 1})")
        if np.any(np.hypot(v[:, 0], v[:, 1]) > MAX_PLAN_SPEED_M_S):
            raise InputError(f"plan: a speed beyond {MAX_PLAN_SPEED_M_S:g} m/s (row "
                             f"{int(np.flatnonzero(np.hypot(v[:, 0], v[:, 1]) > MAX_PLAN_SPEED_M_S)[0])})")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "v_ne", v)
        object.__setattr__(self, "yaw", np.unwrap(yaw))

    @classmethod
    def along(cls, t, v_ne, min_speed: float = 0.05) -> "Plan":
        """A plan from velocities alone: the heading along the velocity, held where the speed is
        under ``min_speed`` (the first such rows take the first heading there is)."""
        v = np.asarray(v_ne, dtype=float).reshape(-1, 2)
        moving = np.hypot(v[:, 0], v[:, 1]) >= min_speed
        yaw = np.arctan2(v[:, 1], v[:, 0])
        if not moving.any():
            return cls(t, v, np.zeros(len(v)))
        idx = np.where(moving, np.arange(len(v)), 0)
        idx = np.maximum.accumulate(idx)
        idx[: int(np.argmax(moving))] = int(np.argmax(moving))
        return cls(t, v, yaw[idx])


PLAN_COLUMNS = ("t", "vn", "ve")
MAX_PLAN_SPEED_M_S = 100.0  # a plan faster than this is a unit or column mistake


def read_plan(path) -> Plan:
    """A plan from a CSV file with the header ``t,vn,ve[,yaw]`` (s, m/s, m/s, rad; ``yaw``, when
    absent, along the velocity: :meth:`Plan.along`). A missing column, a cell that is not a
    finite number or times that do not increase stop with one line naming the file and row."""
    import csv
    from pathlib import Path

    p = Path(path)
    if p.exists() and not p.is_file():  # a folder, a pipe or a device: not a plan (a pipe would block)
        raise InputError(f"{p}: cannot read the plan (not a regular file)")
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:  # a byte-order mark is no part of the header
            rows = list(csv.reader(fh))
    except OSError as e:
        raise InputError(f"{p}: cannot read the plan ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{p}: cannot read the plan (not UTF-8 text: byte {e.start})") from None
    except csv.Error as e:
        raise InputError(f"{p}: cannot read the plan ({e})") from None
    if not rows:
        raise InputError(f"{p}: empty plan file")
    head = [h.strip() for h in rows[0]]
    missing = [c for c in PLAN_COLUMNS if c not in head]
    if missing:
        raise InputError(f"{p}: plan column {missing[0]!r} missing (header: {','.join(head)}; a plan is t,vn,ve[,yaw]: "
                         f"seconds on the dataset's clock, m/s north and east, rad)")
    cols = [head.index(c) for c in PLAN_COLUMNS + (("yaw",) if "yaw" in head else ())]
    vals = []
    for k, r in enumerate(rows[1:], start=2):
        if not r or all(not c.strip() for c in r):
            continue
        try:
            x = [float(r[c]) for c in cols]
        except (IndexError, ValueError):
            raise InputError(f"{p}: line {k}: a cell of {','.join(head[c] for c in cols)} is missing or not a number") from None
        if not all(math.isfinite(a) for a in x):
            raise InputError(f"{p}: line {k}: a non-finite value")
        if math.hypot(x[1], x[2]) > MAX_PLAN_SPEED_M_S:
            raise InputError(f"{p}: line {k}: speed {math.hypot(x[1], x[2]):g} m/s is beyond {MAX_PLAN_SPEED_M_S:g} m/s")
        if vals and x[0] <= vals[-1][0]:
            raise InputError(f"{p}: line {k}: time {x[0]:g} does not increase (previous {vals[-1][0]:g})")
        vals.append(x)
    if not vals:
        raise InputError(f"{p}: the plan has no rows")
    a = np.array(vals)
    if a.shape[1] == 4:
        return Plan(a[:, 0], a[:, 1:3], a[:, 3])
    return Plan.along(a[:, 0], a[:, 1:3])


def write_plan(plan: Plan, path) -> None:
    """Write ``plan`` as :func:`read_plan` reads it (``t,vn,ve,yaw``), atomically."""
    from vanav.io.atomic import atomic_write

    with atomic_write(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("t,vn,ve,yaw\n")
        for t, (vn, ve), yaw in zip(plan.t, plan.v_ne, plan.yaw):
            fh.write(f"{t:.9f},{vn:.6f},{ve:.6f},{yaw:.6f}\n")  # the times to the nanosecond: rows stay apart


def trust_time_along(plan: Plan, t0, C_h, R, heading, D, M, model: DriftModel, limit_m: float,
                     horizon_s: float = 3600.0, every_s: float = 0.1) -> np.ndarray:
    """``trust_s`` per row as :func:`trust_time`, but with the vehicle moving as ``plan`` says
    from each row's time ``t0`` on instead of at its present velocity: the error model of the
    module docstring integrated along the planned velocity and heading (steps of 2 % of the
    time ahead, from 0.05 s), so that a planned speed-up, stop or turn shortens or lengthens the
    trust time as it does the growth of the error. ``R``: ``(n, 3, 3)`` body-to-NED rotations
    (the plan's heading changes turn it); ``D``, ``M``: ``(n, 2, 3)`` the position's
    sensitivities to the DVL's scale and misalignment errors so far (their future growth
    correlates with them, :func:`consider_terms`); the other arguments as :func:`trust_time`'s.
    It is predicted for the first row of every ``every_s`` of ``t0`` (rows in time order) and
    counts down from there, a second per second, over the rest of that interval (0 and NaN, as
    the alert and an unknown covariance, row by row). With a plan of the present velocity held
    it is :func:`trust_time`."""
    t0 = np.asarray(t0, dtype=float).reshape(-1)
    n = t0.size
    C0 = np.asarray(C_h, dtype=float).reshape(n, 2, 2)
    hd = _heading_terms(heading, n, model)
    R = np.asarray(R, dtype=float).reshape(n, 3, 3)
    D = np.asarray(D, dtype=float).reshape(n, 2, 3)
    M = np.asarray(M, dtype=float).reshape(n, 2, 3)
    if n == 0:
        return np.empty(0)
    h = hpl95(C0)
    usable = (np.isfinite(h) & np.isfinite(hd).all(axis=1) & np.isfinite(R).all(axis=(1, 2)) & np.isfinite(D).all(axis=(1, 2))
              & np.isfinite(M).all(axis=(1, 2)))
    state = np.where(~usable, 2, np.where(h > limit_m, 1, 0))  # predicted anew wherever it changes
    with np.errstate(invalid="ignore"):
        b = np.floor(t0 / every_s) if every_s > 0 and np.all(np.diff(t0) >= 0.0) else np.arange(n, dtype=float)
    first = np.r_[True, (b[1:] != b[:-1]) | (state[1:] != state[:-1])] | ~np.isfinite(b)
    idx = np.flatnonzero(first)
    go = idx[state[idx] == 0]  # the others are 0 (alert) or NaN (unknown) as they stand
    k0 = np.clip(np.searchsorted(plan.t, t0[go], side="right") - 1, 0, None).astype(np.int64)
    got = np.zeros(idx.size)
    got[state[idx] == 0] = _march(t0[go], C0[go], hd[go], R[go], D[go], M[go], plan.t, plan.v_ne, plan.yaw, k0,
                                  float(model.q_pos), float(model.scale_var), float(model.mis_var), float(model.q_heading),
                                  float(model.q_bias), float(limit_m), float(horizon_s), _table(0.95))
    owner = np.cumsum(first) - 1  # each row's predicted row
    out = np.maximum(got[owner] - (t0 - t0[idx][owner]), 0.0)
    out[state == 1] = 0.0
    out[state == 2] = np.nan
    return out


@njit(cache=True)
def _radius95(a, b, d, g):
    """hpl95 of one 2 x 2 covariance [[a, b], [b, d]] (:func:`horizontal_radius`, scalar)."""
    half, mean = 0.5 * (a - d), 0.5 * (a + d)
    root = math.sqrt(half * half + b * b)
    l1 = max(mean + root, 0.0)
    l2 = min(max(mean - root, 0.0), l1)
    rho = l2 / l1 if l1 > 0.0 else 1.0
    x = rho * (g.size - 1)
    i = min(int(x), g.size - 2)
    return math.sqrt(l1) * (g[i] + (x - i) * (g[i + 1] - g[i]))


@njit(cache=True)
def _march(t0, C0, hd, R0, D0, M0, pt, pv, pyaw, k0, q_pos, sv, mv, q_h, q_b, limit, horizon, g):
    n = t0.size
    out = np.full(n, np.inf)
    m = pt.size
    P = np.empty((4, 4))
    F = np.empty((4, 4))
    Dk = np.empty((2, 3))
    Mk = np.empty((2, 3))
    A = np.empty((2, 3))
    B = np.empty((2, 3))
    Rf = np.empty((3, 3))
    for r in range(n):  # rows of known inputs and below the limit (trust_time_along sorts out the others)
        h0 = _radius95(C0[r, 0, 0], 0.5 * (C0[r, 0, 1] + C0[r, 1, 0]), C0[r, 1, 1], g)
        # [p_n, p_e, dpsi, beta]: the position, the heading error and the heading-rate bias's
        for i in range(4):
            for j in range(4):
                P[i, j] = 0.0
        P[0, 0], P[0, 1], P[1, 0], P[1, 1] = C0[r, 0, 0], C0[r, 0, 1], C0[r, 1, 0], C0[r, 1, 1]
        P[2, 2], P[3, 3], P[2, 3], P[3, 2] = hd[r, 0], hd[r, 1], hd[r, 2], hd[r, 2]
        P[0, 2], P[1, 2], P[0, 3], P[1, 3] = hd[r, 3], hd[r, 4], hd[r, 5], hd[r, 6]
        P[2, 0], P[2, 1], P[3, 0], P[3, 1] = hd[r, 3], hd[r, 4], hd[r, 5], hd[r, 6]
        for i in range(2):
            for j in range(3):
                Dk[i, j] = D0[r, i, j]
                Mk[i, j] = M0[r, i, j]
        # the plan's heading at t0: its later changes turn the present attitude about the vertical
        k = k0[r]  # the plan's last row at or before t0 (searched outside)
        yaw_a = _plan_at(pt, pyaw, t0[r], k)
        tau, prev = 0.0, h0
        while tau < horizon:
            dt = min(max(0.02 * tau, 0.05), horizon - tau)
            tm = t0[r] + tau + 0.5 * dt
            while k + 1 < m and pt[k + 1] <= tm:
                k += 1
            vn, ve = _plan_at(pt, pv[:, 0], tm, k), _plan_at(pt, pv[:, 1], tm, k)
            dy = _plan_at(pt, pyaw, tm, k) - yaw_a
            cz, sz = math.cos(dy), math.sin(dy)
            # the heading error's lever: dp' = dpsi (z x v) = dpsi (-ve, vn); dpsi' = -beta
            ax, ay = -ve, vn
            for i in range(4):
                for j in range(4):
                    F[i, j] = 1.0 if i == j else 0.0
            F[0, 2], F[1, 2] = ax * dt, ay * dt
            F[0, 3], F[1, 3] = -0.5 * ax * dt * dt, -0.5 * ay * dt * dt
            F[2, 3] = -dt
            P[:, :] = F @ P @ F.T
            # the gyro's angle (q_h) and bias (q_b) random walks over the step, exactly
            d2, d3 = dt * dt, dt * dt * dt
            d4, d5 = d3 * dt, d3 * dt * dt
            lev = (ax, ay)
            for i in range(2):
                for j in range(2):
                    P[i, j] += lev[i] * lev[j] * (q_h * d3 / 3.0 + q_b * d5 / 20.0)
                P[i, 2] += lev[i] * (q_h * d2 / 2.0 + q_b * d4 / 8.0)
                P[2, i] = P[i, 2]
                P[i, 3] += -lev[i] * q_b * d3 / 6.0
                P[3, i] = P[i, 3]
            P[2, 2] += q_h * dt + q_b * d3 / 3.0
            P[2, 3] += -q_b * d2 / 2.0
            P[3, 2] = P[2, 3]
            P[3, 3] += q_b * dt
            P[0, 0] += q_pos * dt
            P[1, 1] += q_pos * dt
            # the DVL's calibration: A = Rf diag(v_b), B = Rf S(v_b), Rf = Rz(dy) R0 (north, east rows)
            for j in range(3):
                Rf[0, j] = cz * R0[r, 0, j] - sz * R0[r, 1, j]
                Rf[1, j] = sz * R0[r, 0, j] + cz * R0[r, 1, j]
                Rf[2, j] = R0[r, 2, j]
            b0 = Rf[0, 0] * vn + Rf[1, 0] * ve
            b1 = Rf[0, 1] * vn + Rf[1, 1] * ve
            b2 = Rf[0, 2] * vn + Rf[1, 2] * ve
            for i in range(2):
                A[i, 0], A[i, 1], A[i, 2] = Rf[i, 0] * b0, Rf[i, 1] * b1, Rf[i, 2] * b2
                B[i, 0] = Rf[i, 1] * b2 - Rf[i, 2] * b1
                B[i, 1] = Rf[i, 2] * b0 - Rf[i, 0] * b2
                B[i, 2] = Rf[i, 0] * b1 - Rf[i, 1] * b0
            for i in range(2):
                for j in range(2):
                    ad, aa, bm, bb = 0.0, 0.0, 0.0, 0.0
                    for l in range(3):
                        ad += A[i, l] * Dk[j, l] + Dk[i, l] * A[j, l]
                        aa += A[i, l] * A[j, l]
                        bm += B[i, l] * Mk[j, l] + Mk[i, l] * B[j, l]
                        bb += B[i, l] * B[j, l]
                    P[i, j] += sv * (dt * ad + dt * dt * aa) + mv * (dt * bm + dt * dt * bb)
            for i in range(2):
                for l in range(3):
                    Dk[i, l] += dt * A[i, l]
                    Mk[i, l] += dt * B[i, l]
            tau += dt
            h = _radius95(P[0, 0], 0.5 * (P[0, 1] + P[1, 0]), P[1, 1], g)
            if h >= limit:
                out[r] = tau - dt + dt * (limit - prev) / (h - prev) if h > prev else tau
                break
            prev = h
    return out


@njit(cache=True)
def _plan_at(pt, pv, t, k):
    """The plan's value at ``t`` (``k``: the last row at or before ``t``; the end rows hold)."""
    if t <= pt[0]:
        return pv[0]
    if k + 1 >= pt.size:
        return pv[pt.size - 1]
    w = (t - pt[k]) / (pt[k + 1] - pt[k])
    return pv[k] + w * (pv[k + 1] - pv[k])
