"""Accuracy and consistency of one estimate against a reference (truth, an RTK INS, a bag topic).

Errors are taken at the reference's times, each paired with the nearest estimate sample within
``max_diff`` (10 ms; evo's nearest-time association, ``evo.core.sync``), after an optional
alignment of the estimate to the reference (``"yaw"``: translation and heading, for estimates in
a frame of their own; ``"se3"``: evo's Umeyama alignment):

* horizontal position error ``e_p = sqrt(dn^2 + de^2)`` (eq. (41)); the 3-D APE and the RPE of
  the translation over ``rpe_delta_m`` metres travelled, as ``evo.core.metrics`` defines them
  (``translation_part``; the RPE over consecutive pairs, picked along the estimate's path; tests
  hold both to evo's own numbers);
* heading error ``e_psi = ssa(psi_hat - psi)`` (eq. (42)), where the reference has an attitude;
* drift as a percentage of the distance travelled: over the whole run (final horizontal error
  over the reference's horizontal path length) and the worst dead-reckoning stretch (growth of
  ``e_p`` over a stretch with no absolute aid, per metre travelled in it);
* NEES of ``[dp_n, dtheta]`` (6 dof; ``dtheta = Log(R_hat^T R)``; 3 dof of position when the
  reference has no attitude) with the covariance of the difference: the estimate's plus the
  reference's own, where the reference reports one (:func:`reference_covariance`: an RTK INS's
  reported accuracies, an Odometry reference's pose covariance, a NavSatFix's position
  covariance). The exact truth of a simulation reports none and adds nothing; a reference
  with reported accuracies that are all zero is taken as exact. ``reference_cov=False`` leaves
  the reference's covariance out (the NEES of a reference taken as exact).

The path length behind the drift figures is taken along the reference's positions one second
apart, so that the noise of a recorded reference (an RTK INS at 50 Hz) does not lengthen it;
with ``align``, the estimate's position covariance is rotated with its positions.

The protection level's honesty: ``hpl_exceeded``, the share of samples whose horizontal error
``e_p`` exceeds ``hpl95_m`` (:mod:`vanav.integrity`; with the reference's own horizontal
covariance added, as in the NEES). An honest bound is exceeded in 5 % of the samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vanav.errors import InputError
from vanav.integrity import hpl95
from vanav.geometry import quat_conj, quat_log, quat_mul, quat_to_euler, rot_to_quat, ssa
from vanav.streams import REFERENCE_SIGMA_COLUMNS, TRAJECTORY_COV_COLUMNS, Table
from vanav.stats import chi2_ppf
from vanav.trajectory import CovarianceStack, Trajectory

__all__ = ["dock_metrics", "Report", "evaluate", "errors_at", "reference_covariance", "ALIGNMENTS"]

ALIGNMENTS = ("none", "yaw", "se3")
#: aiding modes with an absolute fix: a dead-reckoning stretch is a run of rows with none of them
_ABSOLUTE = ("tag", "gnss", "position", "restart")


@dataclass
class Report:
    """Metrics of one estimate; arrays are over the reference times ``t`` (NaN where the reference
    has no attitude for ``e_psi``)."""

    t: np.ndarray
    e_p: np.ndarray
    e_psi: np.ndarray
    e_v: np.ndarray
    nees: np.ndarray
    metrics: dict = field(default_factory=dict)

    def __str__(self) -> str:
        m = self.metrics
        lines = [f"horizontal position: RMSE {m['pos_rmse_m']:.3f} m, 95% {m['pos_p95_m']:.3f} m, max {m['pos_max_m']:.3f} m",
                 f"3-D position (APE): RMSE {m['ape_rmse_m']:.4f} m"]
        if np.isfinite(m.get("rpe_rmse_m", np.nan)):
            lines.append(f"relative position (RPE over {m['rpe_delta_m']:g} m): RMSE {m['rpe_rmse_m']:.3f} m")
        elif "rpe_delta_m" in m:
            lines.append(f"relative position (RPE over {m['rpe_delta_m']:g} m): none (the path is shorter than twice that)")
        if np.isfinite(m["yaw_rmse_deg"]):
            lines.append(f"heading: RMSE {m['yaw_rmse_deg']:.3f} deg, max {m['yaw_max_deg']:.3f} deg"
                         + (f"; velocity RMSE {m['vel_rmse_m_s']:.3f} m/s" if np.isfinite(m["vel_rmse_m_s"]) else ""))
        if m.get("distance_m", 0.0) > 0:
            dr = (f"; worst dead-reckoning stretch {m['dr_drift_pct']:.2f} % of {m['dr_distance_m']:.0f} m"
                  if np.isfinite(m.get("dr_drift_pct", np.nan)) else "")
            along = " (along the estimate: the reference has positions only)" if m.get("distance_of") == "estimate" else ""
            lines.append(f"drift: {m['drift_pct']:.2f} % of the {m['distance_m']:.0f} m travelled{along} (final error){dr}")
        what = "pos+att" if m["nees_dof"] == 6 else "position"
        if np.isfinite(m["nees_mean"]):
            skipped = f"; {m['nees_skipped']} samples without a usable covariance left out" if m.get("nees_skipped") else ""
            if m.get("nees_reference_unknown"):
                skipped += f" ({m['nees_reference_unknown']} of them: the reference's own unknown)"
            lines.append(f"mean NEES ({what}, {m['nees_dof']} dof) {m['nees_mean']:.2f}, "
                         f"{100 * m['nees_in_band']:.0f}% of time inside the 95% band{skipped}")
            if m.get("reference_cov"):
                lines.append(f"  (the NEES with the reference's reported covariance added: {m['reference_cov']})")
            if np.isfinite(m.get("hpl_exceeded", np.nan)):
                lines.append(f"protection level hpl95_m (median {m['hpl95_median_m']:.3f} m): exceeded by the horizontal "
                             f"error in {100 * m['hpl_exceeded']:.1f} % of the samples (5 % is honest)")
            if m.get("align", "none") != "none":
                lines.append("  (the NEES after an alignment: the alignment's own error is not in the covariance)")
        elif m.get("nees_reference_unknown", 0) >= m.get("samples", 1):
            lines.append("NEES: none: the reference's own covariance is unknown in every sample (--exact-reference "
                         "takes the reference as exact)")
        elif m.get("has_covariance"):
            lines.append("NEES: none: the estimate's covariances are not positive definite")
        else:
            lines.append("NEES: the estimate has no covariance")
        if m.get("align", "none") != "none":
            lines.append(f"(after {m['align']} alignment of the estimate to the reference)")
        if m.get("velocity_from") == "differences":
            lines.append("(velocities of poses without a twist: their positions' central differences)")
        return "\n".join(lines)


def reference_covariance(ref: Table, rows=slice(None)) -> np.ndarray | None:
    """The reference's own 6x6 covariance of ``[dp_n, dtheta]`` (``dtheta`` about the body axes)
    at some of its rows, from what it reports; None when it reports nothing (or only zeros).

    A full pose covariance (``cov_n_n..cov_rz_rz``: an Odometry reference) is taken as it is.
    Else the 1-sigma columns: ``sn, se, sd`` on the position's diagonal, and ``sroll, spitch,
    syaw`` -- the accuracies of the Euler angles, as an INS reports them -- mapped to the body
    axes by ``dtheta = T(phi, theta)^-1 dTheta`` (``T`` the Euler-angle rate matrix, ``dTheta/dt = T w``),
    whose inverse is ``[[1, 0, -s_theta], [0, c_phi, s_phi c_theta], [0, -s_phi, c_phi c_theta]]``.
    A position-only reference with ``sigma_m`` (a GNSS file) gives it to all three axes. Rows
    whose reported uncertainty was unusable (read as NaN: unknown) are NaN: no NEES there."""
    n = len(ref.t[rows])
    if all(c in ref for c in TRAJECTORY_COV_COLUMNS):
        C = CovarianceStack(ref[list(TRAJECTORY_COV_COLUMNS)][rows])[:]
        return C if np.any(np.isnan(C)) or np.any(C) else None
    pos, _, att = REFERENCE_SIGMA_COLUMNS
    C = np.zeros((n, 6, 6))
    if all(c in ref for c in pos):
        s = ref[list(pos)][rows]
        C[:, [0, 1, 2], [0, 1, 2]] = s**2
    elif "sigma_m" in ref:
        C[:, [0, 1, 2], [0, 1, 2]] = ref["sigma_m"][rows, None] ** 2
    if all(c in ref for c in att) and all(c in ref for c in ("qw", "qx", "qy", "qz")):
        s = ref[list(att)][rows]
        q = ref[["qw", "qx", "qy", "qz"]][rows]
        eul = quat_to_euler(q / np.linalg.norm(q, axis=1, keepdims=True))
        sf, cf, st, ct = np.sin(eul[:, 0]), np.cos(eul[:, 0]), np.sin(eul[:, 1]), np.cos(eul[:, 1])
        Ti = np.zeros((n, 3, 3))
        Ti[:, 0, 0], Ti[:, 0, 2] = 1.0, -st
        Ti[:, 1, 1], Ti[:, 1, 2] = cf, sf * ct
        Ti[:, 2, 1], Ti[:, 2, 2] = -sf, cf * ct
        C[:, 3:, 3:] = np.einsum("nij,nj,nkj->nik", Ti, s**2, Ti)
    return C if np.any(np.isnan(C)) or np.any(C) else None  # NaN rows: a covariance reported as unusable (unknown)


def _describe_reference_cov(C: np.ndarray | None, has_att: bool) -> str:
    """Words for the report: what the reference's covariance was (medians of its 1-sigma)."""
    if C is None:
        return ""
    d = np.sqrt(np.maximum(np.diagonal(C, axis1=1, axis2=2), 0.0))
    d = d[np.all(np.isfinite(d), axis=1)]
    if d.size == 0:
        return "none usable"
    h = np.median(np.hypot(d[:, 0], d[:, 1]) / np.sqrt(2.0))
    words = f"position {100 * h:.1f} cm horizontal, {100 * np.median(d[:, 2]):.1f} cm vertical"
    if has_att:
        words += (f", roll/pitch {np.degrees(np.median(d[:, 3:5])):.3f} deg, "
                  f"heading {np.degrees(np.median(d[:, 5])):.3f} deg")
    return words + " (1-sigma, medians)"


def _associate(t_est: np.ndarray, t_ref: np.ndarray, max_diff: float):
    """``(k, sel)``: for each reference time the nearest estimate index, and which pairs are within ``max_diff``."""
    k = np.clip(np.searchsorted(t_est, t_ref, side="right"), 0, t_est.size - 1)
    k_prev = np.clip(k - 1, 0, t_est.size - 1)
    k = np.where(np.abs(t_est[k] - t_ref) < np.abs(t_ref - t_est[k_prev]), k, k_prev)
    return k, np.abs(t_est[k] - t_ref) <= max_diff


def _has(ref: Table, cols) -> bool:
    return all(c in ref.columns for c in cols)


def _align(p_est, q_est, p_ref, how: str):
    """``(R, t)`` that maps the estimate's positions onto the reference's (``p' = R p + t``)."""
    if how == "se3":
        from evo.core import geometry as evo_geometry  # evo's Umeyama alignment

        try:
            R, t, _ = evo_geometry.umeyama_alignment(p_est.T, p_ref.T, False)
        except evo_geometry.GeometryException as exc:
            raise InputError(f"se3 alignment: the paired positions do not determine a rotation ({exc}): they must "
                             "not lie on one point or one line") from None
        return R, t
    # yaw: rotation about the down axis and a translation (4 DoF), in closed form
    a, b = p_est - p_est.mean(axis=0), p_ref - p_ref.mean(axis=0)
    psi = np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    c, s = np.cos(psi), np.sin(psi)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R, p_ref.mean(axis=0) - R @ p_est.mean(axis=0)


def errors_at(traj: Trajectory, ref: Table, association: str = "nearest", max_diff: float = 0.01, align: str = "none",
              reference_cov: bool = True):
    """Position, velocity and attitude errors and the NEES at the reference times inside the estimate:
    ``(t, dp, dv, e_psi, nees, k)`` (``k`` the estimate's rows; ``dv`` / ``e_psi`` NaN where the
    reference lacks velocity / attitude). The NEES's covariance is the estimate's plus the
    reference's own (:func:`reference_covariance`) unless ``reference_cov`` is False.

    ``association="nearest"`` pairs each reference time with the nearest estimate sample within
    ``max_diff`` seconds (what evo does, so that the APE agrees with ``evo_ape``);
    ``"interpolate"`` interpolates the estimate's position and velocity linearly.
    """
    return _paired(traj, ref, association, max_diff, align, reference_cov)[:6]


def _paired(traj: Trajectory, ref: Table, association: str, max_diff: float, align: str, reference_cov: bool):
    """:func:`errors_at`'s work: its six results, then the estimate's and the reference's 6x6
    covariances at the pairs (None where there is none), which the NEES used."""
    if align not in ALIGNMENTS:
        raise InputError(f"alignment {align!r}: one of {', '.join(ALIGNMENTS)}")
    if len(traj) == 0 or len(ref) == 0:
        raise InputError(f"the {'estimate' if len(traj) == 0 else 'reference'} is empty")
    full = traj
    rows = np.flatnonzero(np.all(np.isfinite(traj.x[:, [0, 1, 2, 9, 10, 11, 12]]), axis=1))  # not the "invalid" rows
    if rows.size < len(traj):
        if rows.size == 0:
            raise InputError("the estimate has no row with a finite pose")
        traj = traj.rows(rows)
    k, sel = _associate(traj.t, ref.t, max_diff)
    if not np.any(sel):
        raise InputError(f"the reference does not overlap the estimate in time (estimate {traj.t[0]:.3f}..{traj.t[-1]:.3f} s, "
                         f"reference {ref.t[0]:.3f}..{ref.t[-1]:.3f} s, pairs within {max_diff:g} s: none)")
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
    p_ref = ref[["n", "e", "d"]][sel]
    R_al = None
    if align != "none":
        if len(tr) < 3:
            raise InputError(f"{align} alignment needs at least 3 paired samples, the reference gives {len(tr)}")
        R_al, t_al = _align(p, q_hat, p_ref, align)
        p, v = p @ R_al.T + t_al, v @ R_al.T
        q_hat = quat_mul(np.broadcast_to(rot_to_quat(R_al), q_hat.shape), q_hat)
    dp = p_ref - p
    dv = ref[["vn", "ve", "vd"]][sel] - v if _has(ref, ("vn", "ve", "vd")) else np.full_like(dp, np.nan)
    if _has(ref, ("qw", "qx", "qy", "qz")):
        q_ref = ref[["qw", "qx", "qy", "qz"]][sel]
        q_ref = q_ref / np.linalg.norm(q_ref, axis=1, keepdims=True)
        dth = quat_log(quat_mul(quat_conj(q_hat), q_ref))  # R = R_hat Exp(dtheta)
        e_psi = ssa(quat_to_euler(q_hat)[:, 2] - quat_to_euler(q_ref)[:, 2])
        e, idx = np.column_stack([dp, dth]), np.arange(6)
    else:
        e_psi = np.full(len(tr), np.nan)
        e, idx = dp, np.arange(3)
    C_ref = reference_covariance(ref, sel) if reference_cov else None
    if (C_ref is not None or R_al is not None) and traj.cov_pa is None:  # sigmas only: their diagonal
        s = traj.sigma[k][:, [0, 1, 2, 6, 7, 8]]
        C_est = np.zeros((len(tr), 6, 6))
        C_est[:, np.arange(6), np.arange(6)] = s**2
    else:
        C_est = traj.cov_pa[k] if traj.cov_pa is not None else None
    if C_est is not None and R_al is not None:  # the aligned positions' covariance: rotated with them
        J = np.eye(6)
        J[:3, :3] = R_al  # (the body-frame attitude error is unchanged by a rotation of the world)
        C_est = J @ C_est @ J.T
    if C_est is not None:
        C = (C_est if C_ref is None else C_est + C_ref)[:, idx[:, None], idx[None, :]]
        nees = np.full(len(tr), np.nan)
        with np.errstate(invalid="ignore"):
            pd = np.all(np.isfinite(C), axis=(1, 2)) & np.all(np.linalg.eigvalsh(np.nan_to_num(C))[:, :1] > 0, axis=1)
        if np.any(pd):  # a covariance that is not positive definite gives no NEES for its row
            nees[pd] = np.einsum("ni,ni->n", e[pd], np.linalg.solve(C[pd], e[pd][..., None])[..., 0])
    else:
        s = traj.sigma[k][:, [0, 1, 2, 6, 7, 8]][:, idx]
        with np.errstate(invalid="ignore", divide="ignore"):
            nees = np.sum((e / s) ** 2, axis=1)
            nees[~np.isfinite(nees)] = np.nan
    return tr, dp, dv, e_psi, nees, (rows[k] if traj is not full else k), C_est, C_ref


def _ape_rpe(p_est: np.ndarray, p_ref: np.ndarray, delta_m: float) -> tuple[float, float]:
    """``(APE RMSE, RPE RMSE over delta_m metres)`` of the translation on associated pairs, as
    evo's ``APE`` and ``RPE(translation_part, delta_unit=meters, all_pairs=False)`` compute them
    (the RPE NaN where the reference's path is at most ``2 delta_m`` long or no two picked samples
    exist). Positions only: the translation part of evo's error
    pose is the position difference when the attitude is left out of it, as here.

    evo's RPE pairs: walking along the estimate, the path length since the last picked sample is
    summed and a sample is picked (and the sum restarted) once it reaches ``delta_m``; each pair is
    two consecutive picked samples, its error ``(p_est_j - p_est_i) - (p_ref_j - p_ref_i)``."""
    d = p_est - p_ref
    ape = float(np.sqrt(np.mean(np.sum(d * d, axis=1)))) if len(d) else float("nan")
    step = np.linalg.norm(np.diff(p_ref, axis=0), axis=1)
    if len(d) <= 2 or not float(np.sum(step)) > 2 * delta_m:
        return ape, float("nan")
    ids, run = [0], 0.0
    for i, s_i in enumerate(np.linalg.norm(np.diff(p_est, axis=0), axis=1).tolist(), start=1):
        run += s_i
        if run >= delta_m:
            ids.append(i)
            run = 0.0
    if len(ids) < 2:
        return ape, float("nan")
    ids = np.asarray(ids)
    e = np.diff(d[ids], axis=0)
    return ape, float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def _path_length(t: np.ndarray, p: np.ndarray, step_s: float = 0.0) -> np.ndarray:
    """The horizontal distance travelled up to each sample; with ``step_s`` > 0 along the positions
    at least that far apart in time (interpolated between them), so that white noise on the
    positions of a noisy reference does not add to the length."""
    if step_s <= 0.0 or t.size < 3:
        return np.cumsum(np.r_[0.0, np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))])
    keep = np.unique(np.r_[0, np.searchsorted(t, np.arange(t[0], t[-1], step_s)), t.size - 1])
    d = np.cumsum(np.r_[0.0, np.hypot(np.diff(p[keep, 0]), np.diff(p[keep, 1]))])
    return np.interp(t, t[keep], d)


def _drift(e_p, dist, mode) -> dict:
    """Drift per distance travelled (``dist``: the distance up to each sample): whole run, and the
    worst stretch without an absolute aid."""
    out = {"distance_m": float(dist[-1]),
           "drift_pct": float(100.0 * e_p[-1] / dist[-1]) if dist[-1] > 1.0 else float("nan"),
           "dr_drift_pct": float("nan"), "dr_distance_m": 0.0}
    if mode is None:
        return out
    free = ~np.isin(np.asarray(mode, dtype=str), _ABSOLUTE)
    edges = np.flatnonzero(np.diff(np.r_[0, free.astype(int), 0]))
    worst = (float("nan"), 0.0)
    for a, b in zip(edges[0::2], edges[1::2]):
        d = dist[b - 1] - dist[a]
        if d >= 10.0:  # stretches of at least 10 m
            pct = 100.0 * (e_p[b - 1] - e_p[a]) / d
            if not np.isfinite(worst[0]) or pct > worst[0]:
                worst = (float(pct), float(d))
    out["dr_drift_pct"], out["dr_distance_m"] = worst
    return out


def evaluate(traj: Trajectory, reference: Table, dof: int = 6, association: str = "nearest", align: str = "none",
             max_diff: float = 0.01, rpe_delta_m: float = 10.0, reference_cov: bool = True) -> Report:
    """The metrics of one estimate: RMSE, 95th percentile and max of e_p; APE and RPE (evo);
    heading; drift per distance travelled; NEES, with the reference's own covariance added
    unless ``reference_cov`` is False (see the module's description). ``metrics["reference_cov"]``
    says what the reference's covariance was ("" when none was added)."""
    if not (np.isfinite(rpe_delta_m) and rpe_delta_m > 0):
        raise InputError(f"RPE distance {rpe_delta_m!r}: must be a positive number of metres")
    if not (np.isfinite(max_diff) and max_diff > 0):
        raise InputError(f"association window {max_diff!r}: must be a positive number of seconds")
    tr, dp, dv, e_psi, nees, k, C_est, C_ref = _paired(traj, reference, association, max_diff, align, reference_cov)
    C_h = (C_est[:, :2, :2] if C_est is not None else traj.horizontal_cov(k)) + (C_ref[:, :2, :2] if C_ref is not None else 0.0)
    hpl = hpl95(C_h)
    ref_unknown = int(np.sum(~np.all(np.isfinite(C_ref), axis=(1, 2)))) if C_ref is not None else 0
    e_p = np.hypot(dp[:, 0], dp[:, 1])
    e_v = np.linalg.norm(dv, axis=1)
    nees_dof = dof if _has(reference, ("qw", "qx", "qy", "qz")) else 3
    lo, hi = chi2_ppf(0.025, nees_dof), chi2_ppf(0.975, nees_dof)
    p_ref = reference[["n", "e", "d"]][np.searchsorted(reference.t, tr)]  # tr: the reference's own times
    ape, rpe = _ape_rpe(p_ref - dp, p_ref, rpe_delta_m)
    finite = np.isfinite(nees)
    if finite.sum() < 0.5 * finite.size:  # mostly without a covariance: none
        finite[:] = False
    modes = np.asarray(traj.mode)[k] if len(traj.mode) == len(traj) else None
    if modes is not None and not np.any(modes != ""):
        modes = None  # an estimate from a TUM file or a bag topic: no aiding modes, no dead-reckoning stretches
    has_att = _has(reference, ("qw", "qx", "qy", "qz"))
    path = p_ref if has_att else p_ref - dp  # a positions-only reference (GNSS) is noisy: the estimate's path
    dist = _path_length(tr, path, 1.0 if has_att else 0.0)  # along the reference's positions 1 s apart
    with np.errstate(invalid="ignore"):
        metrics = {
            "pos_rmse_m": float(np.sqrt(np.mean(e_p**2))),
            "ape_rmse_m": ape,  # 3-D, evo_ape's translation APE
            "rpe_rmse_m": rpe,
            "rpe_delta_m": float(rpe_delta_m),
            "pos_p95_m": float(np.percentile(e_p, 95)),
            "pos_max_m": float(np.max(e_p)),
            "yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(e_psi**2)))),
            "yaw_max_deg": float(np.degrees(np.max(np.abs(e_psi)))),
            "vel_rmse_m_s": float(np.sqrt(np.mean(e_v**2))),
            "nees_mean": float(np.mean(nees[finite])) if np.any(finite) else float("nan"),
            "nees_dof": nees_dof,
            "nees_in_band": float(np.mean((nees[finite] >= lo) & (nees[finite] <= hi))) if np.any(finite) else float("nan"),
            "nees_skipped": int(np.sum(~finite)) if np.any(finite) else 0,
            "nees_reference_unknown": ref_unknown,
            "hpl_exceeded": float(np.mean(e_p[np.isfinite(hpl)] > hpl[np.isfinite(hpl)])) if np.any(np.isfinite(hpl)) else float("nan"),
            "hpl95_median_m": float(np.median(hpl[np.isfinite(hpl)])) if np.any(np.isfinite(hpl)) else float("nan"),
            "dnv_1m_95": bool(np.percentile(e_p, 95) <= 1.0),
            "align": align,
            "samples": int(tr.size),
            "has_covariance": traj.cov_pa is not None or bool(np.any(np.isfinite(traj.sigma))),
            "distance_of": "reference" if has_att else "estimate",
            "reference_cov": _describe_reference_cov(C_ref, has_att),
            **_drift(e_p, dist, modes),
        }
    return Report(tr, e_p, e_psi, e_v, nees, metrics)


def dock_metrics(report: Report, reference: Table, site, radius_m: float = 20.0) -> dict:
    """A harbor with several tag regions (``site``: a :class:`~vanav.models.TagSite`): the
    horizontal error while within ``radius_m`` of any bundle's tags (its 95th percentile, goal:
    under DNV's 1 m) and each leg between two docks -- from leaving one bundle's radius to
    reaching the next's -- with its length along the reference, the largest error on it and that
    error per distance travelled (the drift of dead reckoning between docks). ``near_p95_by_bundle``
    gives the 95th percentile near each bundle on its own."""
    t = report.t
    p = reference[["n", "e"]][np.clip(np.searchsorted(reference.t, t), 0, len(reference) - 1)]
    tags = [b.tag_positions_n() for b in site.bundles]
    dist = np.stack([np.min(np.linalg.norm(p[:, None, :] - np.array(list(c.values()))[None, :, :2], axis=2), axis=1)
                     for c in tags], axis=1)  # (samples, bundles): to the nearest tag of each
    near = dist.min(axis=1) <= radius_m
    which = np.where(near, dist.argmin(axis=1), -1)
    path = _path_length(t, np.column_stack([p, np.zeros(len(p))]), 1.0)
    legs = []
    last, left = None, None  # the bundle last near, the sample the vehicle left its radius
    for i in range(t.size):
        if which[i] >= 0:
            if last is not None and left is not None:
                d = float(path[i] - path[left])
                e = float(np.max(report.e_p[left:i + 1]))
                legs.append({"from": site[last].name, "to": site[which[i]].name, "distance_m": d,
                             "max_error_m": e, "drift_pct": 100.0 * e / d if d > 1.0 else float("nan")})
            last, left = int(which[i]), None
        elif last is not None and left is None:
            left = i
    legs = [leg for leg in legs if leg["from"] != leg["to"] or leg["distance_m"] > 2 * radius_m]
    by_bundle = {b.name: float(np.percentile(report.e_p[which == j], 95)) if np.any(which == j) else float("nan")
                 for j, b in enumerate(site.bundles)}
    return {"near_p95_m": float(np.percentile(report.e_p[near], 95)) if near.any() else float("nan"),
            "near_p95_by_bundle": by_bundle, "near_fraction": float(np.mean(near)), "radius_m": float(radius_m),
            "legs": legs}
