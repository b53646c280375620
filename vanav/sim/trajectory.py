"""Smooth, mutually consistent 6-DOF truth for a small USV.

The motion is written as analytic functions of time, so that position, velocity,
acceleration, attitude, angular rate and specific force agree exactly:

* surge ``u(t)`` and heading ``psi(t)`` are sums of quintic smooth steps (C2), sway
  ``v(t)`` a slow oscillation; they are horizontal (yaw-frame) speeds, so
  ``[vn, ve] = R_z(psi) [u, v]`` and ``[an, ae] = R_z(psi) [u' - r v, v' + r u]``, ``r = psi'``;
* roll and pitch are wave-induced oscillations plus heel in turns (``k_heel r``) and a
  speed-dependent trim (``k_trim u``); heave is a few centimetres of waves;
* the horizontal position is the integral of the velocity (three-point Gauss-Legendre per
  10 ms interval: exact to ~1e-12 m for this smooth motion);
* body rate from the ZYX Euler rates, specific force ``f_b = R^T (a_n - g_n)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vanav.geometry import euler_to_quat, quat_to_rot

__all__ = ["SmoothSteps", "Waves", "HarborTrajectory", "TruthSamples"]

_GL_X = np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
_GL_W = np.array([5.0, 8.0, 5.0]) / 9.0


def _smoothstep(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic smooth step ``s = 10 t^3 - 15 t^4 + 6 t^5`` on [0, 1] and its two derivatives."""
    t = np.clip(tau, 0.0, 1.0)
    inside = (tau > 0.0) & (tau < 1.0)
    s = t**3 * (10.0 - 15.0 * t + 6.0 * t * t)
    ds = np.where(inside, 30.0 * t * t * (1.0 - t) ** 2, 0.0)
    dds = np.where(inside, 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t), 0.0)
    return s, ds, dds


@dataclass(frozen=True)
class SmoothSteps:
    """``x(t) = x0 + sum_k delta_k s((t - t_k) / T_k)``: piecewise-constant targets joined smoothly.

    ``steps`` holds ``(t_start, duration, delta)`` triples.
    """

    x0: float
    steps: tuple[tuple[float, float, float], ...] = ()

    def eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        if len(self.steps) > 32 and t.ndim == 1 and t.size > 1 and np.all(t[1:] >= t[:-1]):
            return self._eval_many(t)
        x = np.full_like(t, self.x0)
        dx = np.zeros_like(t)
        ddx = np.zeros_like(t)
        for t_k, T, d in self.steps:
            s, ds, dds = _smoothstep((t - t_k) / T)
            x += d * s
            dx += d * ds / T
            ddx += d * dds / (T * T)
        return x, dx, ddx

    def _eval_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`eval` of a long schedule (a mission of hours) on sorted times: each step is
        evaluated only where it ramps; the steps already complete add their deltas through a
        cumulative sum (the same function, summed in another order: the short schedules of the
        paper's scenarios keep the plain sum, so that their samples stay bit for bit)."""
        st = np.array(self.steps, dtype=float).reshape(-1, 3)
        ends = st[:, 0] + st[:, 1]
        order = np.argsort(ends, kind="stable")
        done = np.concatenate([[0.0], np.cumsum(st[order, 2])])
        x = self.x0 + done[np.searchsorted(ends[order], t, side="right")]
        dx = np.zeros_like(t)
        ddx = np.zeros_like(t)
        for (t_k, T, d), i0, i1 in zip(self.steps, np.searchsorted(t, st[:, 0], side="right"),
                                        np.searchsorted(t, ends, side="left")):
            if i1 <= i0:
                continue
            s, ds, dds = _smoothstep((t[i0:i1] - t_k) / T)
            x[i0:i1] += d * s
            dx[i0:i1] += d * ds / T
            ddx[i0:i1] += d * dds / (T * T)
        return x, dx, ddx


@dataclass(frozen=True)
class Waves:
    """Sum of sinusoids ``sum a_k sin(w_k t + phi_k)`` with its first two derivatives."""

    amplitudes: tuple[float, ...] = ()
    omegas: tuple[float, ...] = ()
    phases: tuple[float, ...] = ()

    def eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        x = np.zeros_like(t)
        dx = np.zeros_like(t)
        ddx = np.zeros_like(t)
        for a, w, ph in zip(self.amplitudes, self.omegas, self.phases):
            arg = w * t + ph
            x += a * np.sin(arg)
            dx += a * w * np.cos(arg)
            ddx -= a * w * w * np.sin(arg)
        return x, dx, ddx

    @classmethod
    def random(cls, rng: np.random.Generator, amplitude: float, periods: tuple[float, ...]) -> "Waves":
        n = len(periods)
        amps = amplitude * rng.uniform(0.5, 1.0, n) / np.sqrt(n)
        return cls(tuple(amps), tuple(2 * np.pi / np.asarray(periods)), tuple(rng.uniform(0, 2 * np.pi, n)))


@dataclass
class TruthSamples:
    """Truth at times ``t``: NED position/velocity/acceleration, attitude, body rate and force."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    euler: np.ndarray
    q: np.ndarray
    R: np.ndarray
    w_b: np.ndarray
    f_b: np.ndarray

    @property
    def v_b(self) -> np.ndarray:
        return np.einsum("nji,nj->ni", self.R, self.v)


@dataclass
class HarborTrajectory:
    """A USV manoeuvre: surge/heading schedules plus waves, from ``p0`` [m, NED]."""

    surge: SmoothSteps
    heading: SmoothSteps
    p0: tuple[float, float, float]
    duration: float
    sway: Waves = field(default_factory=Waves)
    roll_waves: Waves = field(default_factory=Waves)
    pitch_waves: Waves = field(default_factory=Waves)
    heave: Waves = field(default_factory=Waves)
    k_heel: float = 0.2  # roll [rad] per yaw rate [rad/s]
    k_trim: float = 0.01  # pitch [rad] per surge [m/s]
    g: float = 9.82
    grid_dt: float = 0.01

    def __post_init__(self):
        n = int(np.ceil((self.duration + 1.0) / self.grid_dt)) + 1
        self._grid = np.arange(n) * self.grid_dt
        inc = self._integral(self._grid[:-1], np.full(n - 1, self.grid_dt))
        self._pos_grid = np.vstack([np.zeros((1, 2)), np.cumsum(inc, axis=0)])

    def plan(self, dt: float = 0.1):
        """The manoeuvre as its autopilot commands it, a :class:`~vanav.integrity.Plan`: the
        surge and heading schedules every ``dt`` seconds, without the waves' sway."""
        from vanav.integrity import Plan

        t = np.arange(0.0, self.duration + 0.5 * dt, dt)
        u, _, _ = self.surge.eval(t)
        psi, _, _ = self.heading.eval(t)
        return Plan(t, np.column_stack([np.cos(psi) * u, np.sin(psi) * u]), psi)

    # horizontal velocity in NED
    def _vel_h(self, t: np.ndarray) -> np.ndarray:
        u, _, _ = self.surge.eval(t)
        v, _, _ = self.sway.eval(t)
        psi, _, _ = self.heading.eval(t)
        c, s = np.cos(psi), np.sin(psi)
        return np.stack([c * u - s * v, s * u + c * v], axis=-1)

    def _integral(self, t0: np.ndarray, h: np.ndarray) -> np.ndarray:
        mid = t0 + 0.5 * h
        acc = np.zeros((t0.size, 2))
        for x, w in zip(_GL_X, _GL_W):
            acc += w * self._vel_h(mid + 0.5 * h * x)
        return acc * (0.5 * h)[:, None]

    def sample(self, t) -> TruthSamples:
        """Evaluate the truth at times ``t`` (seconds since the start)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if t.min() < 0.0 or t.max() > self.duration + 1.0:
            raise ValueError("trajectory sampled outside its time span")
        k = np.minimum((t / self.grid_dt).astype(int), self._grid.size - 2)
        p_h = self._pos_grid[k] + self._integral(self._grid[k], t - self._grid[k])

        u, du, _ = self.surge.eval(t)
        v, dv, _ = self.sway.eval(t)
        psi, r, dr = self.heading.eval(t)
        c, s = np.cos(psi), np.sin(psi)
        vn = np.stack([c * u - s * v, s * u + c * v], axis=-1)
        ax_h, ay_h = du - r * v, dv + r * u
        an = np.stack([c * ax_h - s * ay_h, s * ax_h + c * ay_h], axis=-1)
        d, dd, ddd = self.heave.eval(t)

        phi_w, dphi_w, _ = self.roll_waves.eval(t)
        th_w, dth_w, _ = self.pitch_waves.eval(t)
        phi = phi_w + self.k_heel * r
        dphi = dphi_w + self.k_heel * dr
        theta = th_w - self.k_trim * u
        dtheta = dth_w - self.k_trim * du

        p = np.column_stack([p_h + np.asarray(self.p0[:2]), self.p0[2] + d])
        vel = np.column_stack([vn, dd])
        acc = np.column_stack([an, ddd])
        euler = np.column_stack([phi, theta, psi])
        q = euler_to_quat(phi, theta, psi)
        R = quat_to_rot(q)
        # ZYX Euler rates -> body rates (Fossen, inverse of T(Theta)).
        sph, cph, sth, cth = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
        w_b = np.column_stack([dphi - r * sth, dtheta * cph + r * cth * sph, -dtheta * sph + r * cth * cph])
        g_n = np.array([0.0, 0.0, self.g])
        f_b = np.einsum("nji,nj->ni", R, acc - g_n)
        return TruthSamples(t, p, vel, acc, euler, q, R, w_b, f_b)
