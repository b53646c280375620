"""Accuracy and consistency of one estimate against a reference (truth or RTK INS).

Errors are taken at the reference's times, each paired with the nearest estimate sample
within 10 ms (as evo associates; linear interpolation of position and velocity on request):

* horizontal position error ``e_p = sqrt(dn^2 + de^2)`` (eq. (41));
* heading error ``e_psi = ssa(psi_hat - psi)`` (eq. (42));
* NEES of ``[dp_n, dtheta]`` (6 dof; ``dtheta = Log(R_hat^T R)``) from the estimate's 6x6
  covariance (or its 1-sigma columns when only those are known).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vanav.errors import InputError
from vanav.geometry import quat_conj, quat_log, quat_mul, quat_to_euler, ssa
from vanav.streams import Table
from vanav.stats import chi2_ppf
from vanav.trajectory import Trajectory

__all__ = ["Report", "evaluate", "errors_at"]


@dataclass
class Report:
    """Metrics of one estimate; arrays are over the reference times ``t``."""

    t: np.ndarray
    e_p: np.ndarray
    e_psi: np.ndarray
    e_v: np.ndarray
    nees: np.ndarray
    metrics: dict = field(default_factory=dict)

    def __str__(self) -> str:
        m = self.metrics
        return (f"horizontal position: RMSE {m['pos_rmse_m']:.3f} m, 95% {m['pos_p95_m']:.3f} m, max {m['pos_max_m']:.3f} m\n"
                f"3-D position (APE): RMSE {m['ape_rmse_m']:.9f} m\n"
                f"heading: RMSE {m['yaw_rmse_deg']:.3f} deg, max {m['yaw_max_deg']:.3f} deg; velocity RMSE {m['vel_rmse_m_s']:.3f} m/s\n"
                f"mean NEES (pos+att, 6 dof) {m['nees_mean']:.2f}, {100 * m['nees_in_band']:.0f}% of time inside the 95% band")


def errors_at(traj: Trajectory, ref: Table, association: str = "nearest", max_diff: float = 0.01):
    """Position, velocity and attitude errors and the NEES at the reference times inside the estimate.

    ``association="nearest"`` pairs each reference time with the nearest estimate sample within
    ``max_diff`` seconds (what evo does, so that the APE agrees with ``evo_ape``);
    ``"interpolate"`` interpolates the estimate's position and velocity linearly.
    """
    k = np.clip(np.searchsorted(traj.t, ref.t, side="right"), 0, len(traj) - 1)
    k_prev = np.clip(k - 1, 0, len(traj) - 1)
    k = np.where(np.abs(traj.t[k] - ref.t) < np.abs(ref.t - traj.t[k_prev]), k, k_prev)
    sel = np.abs(traj.t[k] - ref.t) <= max_diff
    if not np.any(sel):
        raise InputError("the reference does not overlap the estimate in time")
    tr = ref.t[sel]
    k = k[sel]
    if association == "interpolate":
        p = np.column_stack([np.interp(tr, traj.t, traj.p[:, i]) for i in range(3)])
        v = np.column_stack([np.interp(tr, traj.t, traj.v[:, i]) for i in range(3)])
    elif association == "nearest":
        p, v = traj.p[k], traj.v[k]
    else:
        raise ValueError(f"association must be 'nearest' or 'interpolate', not {association!r}")
    q_hat = traj.q[k]
    q_ref = ref[["qw", "qx", "qy", "qz"]][sel]
    q_ref = q_ref / np.linalg.norm(q_ref, axis=1, keepdims=True)
    dp = ref[["n", "e", "d"]][sel] - p
    dv = ref[["vn", "ve", "vd"]][sel] - v
    dth = quat_log(quat_mul(quat_conj(q_hat), q_ref))  # R = R_hat Exp(dtheta)
    e_psi = ssa(quat_to_euler(q_hat)[:, 2] - quat_to_euler(q_ref)[:, 2])
    e = np.column_stack([dp, dth])
    if traj.cov_pa is not None:
        C = traj.cov_pa[k]
        nees = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])
    else:
        s = traj.sigma[k][:, [0, 1, 2, 6, 7, 8]]
        nees = np.sum((e / s) ** 2, axis=1)
    return tr, dp, dv, e_psi, nees


def evaluate(traj: Trajectory, reference: Table, dof: int = 6, association: str = "nearest") -> Report:
    """The metrics of one estimate (RMSE, 95th percentile and max of e_p; heading; NEES)."""
    tr, dp, dv, e_psi, nees = errors_at(traj, reference, association)
    e_p = np.hypot(dp[:, 0], dp[:, 1])
    e_v = np.linalg.norm(dv, axis=1)
    lo, hi = chi2_ppf(0.025, dof), chi2_ppf(0.975, dof)
    metrics = {
        "pos_rmse_m": float(np.sqrt(np.mean(e_p**2))),
        "ape_rmse_m": float(np.sqrt(np.mean(np.sum(dp**2, axis=1)))),  # 3-D, as evo_ape's translation APE
        "pos_p95_m": float(np.percentile(e_p, 95)),
        "pos_max_m": float(np.max(e_p)),
        "yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(e_psi**2)))),
        "yaw_max_deg": float(np.degrees(np.max(np.abs(e_psi)))),
        "vel_rmse_m_s": float(np.sqrt(np.mean(e_v**2))),
        "nees_mean": float(np.mean(nees)),
        "nees_in_band": float(np.mean((nees >= lo) & (nees <= hi))),
        "dnv_1m_95": bool(np.percentile(e_p, 95) <= 1.0),
    }
    return Report(tr, e_p, e_psi, e_v, nees, metrics)
