"""What the smoothers write: the one trajectory format at the IMU rate (or the keyframes), with
the keyframes' marginals as 1-sigma columns and NEES covariances, and per-sensor residuals."""

from __future__ import annotations

import numpy as np

from vanav.geometry import quat_to_rot
from vanav.measurements import mode_labels
from vanav.runstats import NisSeries, RunStats
from vanav.trajectory import Trajectory

from vanav.graph import _kernels as kern
from vanav.graph.problem import Problem

__all__ = ["covariance_to_error_state", "keyframe_trajectory", "nis_by_sensor"]


def covariance_to_error_state(R: np.ndarray, cov_X: np.ndarray) -> np.ndarray:
    """Pose3 marginal ``[omega, v_body]`` -> the ``[dp_n, dtheta]`` 6x6 of the trajectory (NEES),
    for one keyframe or a stack (``R`` ``(..., 3, 3)``, ``cov_X`` ``(..., 6, 6)``)."""
    R = np.asarray(R, dtype=float)
    T = np.zeros(R.shape[:-2] + (6, 6))
    T[..., 0:3, 3:6] = R
    T[..., 3:6, 0:3] = np.eye(3)
    return T @ cov_X @ np.swapaxes(T, -1, -2)


def keyframe_trajectory(prob: Problem, xk: np.ndarray, cov_X: np.ndarray, cov_V: np.ndarray, backend: str,
                        blend: bool, stats: RunStats, nis: dict) -> Trajectory:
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
    mode = mode_labels(t, prob.meas.sensor, prob.meas.t)
    return Trajectory(t, x, sig, mode, backend, cpa, prob.ds.t0_ns, stats, nis)


def nis_by_sensor(prob: Problem, e2: np.ndarray, dim: np.ndarray) -> dict[str, NisSeries]:
    """Normalised residuals per sensor (e^2 of the whitened residual), of the measurements evaluated."""
    out = {}
    for name in sorted(set(prob.meas.sensor)):
        sensor = prob.meas.sensor == name
        mine = sensor & (dim > 0)
        out[name] = NisSeries(prob.meas.t[mine], e2[mine], np.ones(int(mine.sum()), dtype=bool),
                              int(prob.meas.dim[sensor][0]))
    return out
