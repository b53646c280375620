"""Figures (matplotlib, PNG). Each function draws one figure from library objects and writes it
atomically; nothing here computes navigation results."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vanav.dataset import Dataset
from vanav.geometry import quat_to_euler, quat_to_rot
from vanav.io.atomic import atomic_write
from vanav.models import DvlModel, ImuModel, TagSite
from vanav.stats import chi2_ppf
from vanav.suite import DvlConfig

__all__ = ["pyplot", "save_figure", "mission_overview", "error_figure", "track_figure", "dvl_figure", "tag_acceptance_transitions"]


def pyplot():
    """matplotlib's pyplot on the Agg backend (matplotlib loads here, on the first figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def mission_overview(ds: Dataset, path: str | os.PathLike) -> Path:
    """Track with the tag bundle and accepted tag poses; speed; DVL bottom lock; tag distance."""
    plt = pyplot()
    truth = ds.truth if ds.truth is not None else ds.rtk
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.1, 1]})
    ax = axes[0]
    if truth is not None:
        ax.plot(truth["e"], truth["n"], "k-", lw=1.2, label="truth track")
        ax.plot(truth["e"][0], truth["n"][0], "go", label="start")
    model = TagSite.from_suite(ds.suite) if ds.suite.tags else None
    if model is not None:
        tags = model.tag_points_n()
        ax.plot(tags[:, 1], tags[:, 0], "rs", ms=6, label="tags")
    status = ""
    if ds.tag_pose is not None and model is not None:
        tp = ds.tag_pose
        acc = model.accepted(tp)
        pts = model.body_positions(tp)
        ax.plot(pts[acc, 1], pts[acc, 0], ".", color="tab:blue", ms=2, label="accepted tag poses (Alg. 1)")
        ax.plot(pts[~acc, 1], pts[~acc, 0], ".", color="tab:orange", ms=2, label="rejected tag poses")
        status = f", {int(acc.sum())}/{len(tp)} tag poses accepted"
    _track_axes(ax, f"{ds.name}: track{status}")

    ax = axes[1]  # speed on the left axis [m/s], distance on the right [m]: one unit per axis
    ax2 = ax.twinx()
    if truth is not None:
        v = np.linalg.norm(truth[["vn", "ve"]], axis=1)
        ax.plot(truth.t, v, "k-", lw=1, label="speed over ground")
        pts = model.tag_points_n() if model is not None else np.zeros((1, 3))
        near = np.min(np.hypot(truth["n"][:, None] - pts[None, :, 0], truth["e"][:, None] - pts[None, :, 1]), axis=1)
        ax2.plot(truth.t, near, "r-", lw=1, label="distance to the nearest tag")
    if ds.dvl is not None:
        bad = ds.dvl["valid"] == 0
        ax.plot(ds.dvl.t[bad], np.full(int(bad.sum()), -0.05), "|", color="tab:red", ms=8, label="DVL without bottom lock")
    if model is not None:
        ax2.axhline(model[0].d_thres, color="r", ls=":", lw=1, label="d_thres (Algorithm 1)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("speed over ground [m/s]")
    ax2.set_ylabel("distance to the nearest tag [m]", color="r")
    ax.grid(True, alpha=0.3)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    ax.set_title("speed, tag distance and DVL bottom lock")
    return save_figure(fig, path)


def _track_axes(ax, title: str) -> None:
    """A north-up, east-right track panel at true scale."""
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)


def save_figure(fig, path) -> Path:
    """Write a figure as PNG, atomically, and release it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return path


def error_figure(runs: dict, path: str | os.PathLike, title: str = "") -> Path:
    """The paper's Figs.: e_p (41) and e_psi (42) over time with 3-sigma bounds, and the NEES.

    ``runs`` maps a label to ``(trajectory, report)`` (a :class:`vanav.evaluate.Report`).
    """

    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    for i, (label, (tr, rep)) in enumerate(runs.items()):
        color = f"C{i}"
        k = np.clip(np.searchsorted(tr.t, rep.t), 0, len(tr) - 1)
        s_h = np.hypot(tr.sigma[k, 0], tr.sigma[k, 1])
        axes[0].plot(rep.t, 100.0 * np.maximum(rep.e_p, 1e-4), color=color, lw=1.2, label=f"{label}: e_p")
        if np.any(np.isfinite(s_h)):
            axes[0].plot(rep.t, 300.0 * s_h, color=color, lw=0.8, ls="--", label=f"{label}: 3 sigma")
        axes[1].plot(rep.t, np.degrees(rep.e_psi), color=color, lw=1.2, label=f"{label}: e_psi")
        if np.any(np.isfinite(tr.sigma[k, 8])):
            axes[1].plot(rep.t, 3 * np.degrees(tr.sigma[k, 8]), color=color, lw=0.8, ls="--", label=f"{label}: +-3 sigma")
            axes[1].plot(rep.t, -3 * np.degrees(tr.sigma[k, 8]), color=color, lw=0.8, ls="--")
        axes[2].semilogy(rep.t, np.maximum(rep.nees, 1e-3), color=color, lw=0.6, alpha=0.8, label=f"{label}: NEES")
        dr = tr.mode[k] == "dead-reckoning"
        if np.any(dr):
            axes[0].fill_between(rep.t, 0, 1, where=dr, transform=axes[0].get_xaxis_transform(), color=color, alpha=0.06)
    from matplotlib.ticker import FuncFormatter, LogLocator

    axes[0].axhline(100.0, color="k", lw=0.8, ls=":", label="DNV 1 m")
    axes[0].set_ylabel("horizontal error e_p [cm]")
    axes[0].set_yscale("log")  # ticks at 1, 2, 5 of each decade: centimetres and metres both readable
    axes[0].yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    axes[0].yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    lows = [np.nanpercentile(100.0 * rep.e_p, 1) for _, rep in runs.values() if np.any(np.isfinite(rep.e_p))]
    if lows:  # from the decade below the errors' 1st percentile: the spikes down to zero do not squash the axis
        axes[0].set_ylim(bottom=10.0 ** np.floor(np.log10(max(min(lows), 1e-3))))
    if not any(np.any(np.isfinite(rep.nees)) for _, rep in runs.values()):
        axes[2].text(0.5, 0.5, "no covariance: no NEES", transform=axes[2].transAxes, ha="center", va="center")
    axes[1].set_ylabel("heading error e_psi [deg]")
    lo, hi = chi2_ppf(0.025, 6), chi2_ppf(0.975, 6)
    axes[2].axhline(lo, color="k", lw=0.8, ls=":")
    axes[2].axhline(hi, color="k", lw=0.8, ls=":", label="95% band (6 dof)")
    axes[2].set_ylabel("NEES (pos+att)")
    axes[2].set_xlabel("time [s]  (shaded: DVL dead reckoning)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    if title:
        axes[0].set_title(title)
    return save_figure(fig, path)


def tag_acceptance_transitions(ds: Dataset, hold_s: float = 0.5) -> list[tuple[float, bool]]:
    """Times at which tag aiding starts (``True``) or stops (``False``): an accepted tag pose
    (Algorithm 1) within the last ``hold_s`` seconds counts as aiding."""
    if ds.tag_pose is None or ds.suite.tags is None:
        return []
    t_acc = np.unique(ds.tag_pose.t[TagSite.from_suite(ds.suite).accepted(ds.tag_pose)])
    out: list[tuple[float, bool]] = []
    if t_acc.size == 0:
        return out
    out.append((float(t_acc[0]), True))
    gaps = np.flatnonzero(np.diff(t_acc) > hold_s)
    for g in gaps:
        out.append((float(t_acc[g] + hold_s), False))
        out.append((float(t_acc[g + 1]), True))
    if t_acc[-1] + hold_s < ds.imu.t[-1]:
        out.append((float(t_acc[-1] + hold_s), False))
    return out


def track_figure(ds: Dataset, trajs: dict, reference, path: str | os.PathLike) -> Path:
    """North/east track and heading of each estimate beside the reference, with the tag bundle and
    the times tag aiding starts (green) and stops (red)."""

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(14, 5.5), gridspec_kw={"width_ratios": [1, 1.3]})
    ax, axh = axes
    trans = tag_acceptance_transitions(ds)
    if reference is not None:
        ax.plot(reference["e"], reference["n"], "k-", lw=1.6, label="reference")
        yaw_ref = quat_to_euler(reference[["qw", "qx", "qy", "qz"]])[:, 2]
        axh.plot(reference.t, np.degrees(np.unwrap(yaw_ref)), "k-", lw=1.6, label="reference")
    for i, (name, tr) in enumerate(trajs.items()):
        c = f"C{i}"
        ax.plot(tr.p[:, 1], tr.p[:, 0], color=c, lw=1.0, label=name)
        axh.plot(tr.t, np.degrees(np.unwrap(tr.rpy[:, 2])), color=c, lw=1.0, label=name)
        for t_x, on in trans:
            k = min(int(np.searchsorted(tr.t, t_x)), len(tr) - 1)
            ax.plot(tr.p[k, 1], tr.p[k, 0], "^" if on else "v", color="g" if on else "r", ms=7)
    if ds.suite.tags is not None:
        tags = TagSite.from_suite(ds.suite).tag_points_n()
        ax.plot(tags[:, 1], tags[:, 0], "rs", ms=6, label="tags")
    for t_x, on in trans:
        axh.axvline(t_x, color="g" if on else "r", lw=0.9, ls="--")
    ax.plot([], [], "g^", label="tag aiding starts")
    ax.plot([], [], "rv", label="tag aiding stops")
    _track_axes(ax, f"{ds.name}: north/east track")
    axh.set_xlabel("time [s]  (dashed: tag aiding starts green / stops red)")
    axh.set_ylabel("heading [deg] (unwrapped)")
    axh.grid(True, alpha=0.3)
    axh.legend(loc="best", fontsize=8)
    axh.set_title("heading")
    return save_figure(fig, path)


def dvl_figure(ds: Dataset, reference, path: str | os.PathLike) -> Path:
    """Surge and sway of the reference (its NED velocity in body axes) against the DVL's (rotated
    into body axes, the lever-arm rate removed; accepted and rejected samples), and the accumulated DVL
    outliers (rejected samples) against the samples received."""

    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True, gridspec_kw={"height_ratios": [1, 1, 0.8]})

    dvl = DvlModel.from_config(ds.suite.dvl or DvlConfig())
    tab = ds.dvl
    # the DVL point's velocity in body axes, less the lever-arm rate w x l (gyro interpolated)

    _, w_b = ImuModel.from_config(ds.suite.imu).to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    w_at = np.column_stack([np.interp(tab.t, ds.imu.t, w_b[:, i]) for i in range(3)])
    v_body = tab[["vx", "vy", "vz"]] @ dvl.R_dvl_to_body.T - np.cross(w_at, dvl.lever_arm)
    alt = tab["altitude"] if "altitude" in tab else np.full(len(tab), np.nan)
    bad = np.array([dvl.reject_reason(v, bool(ok), a) is not None for v, ok, a in zip(tab[["vx", "vy", "vz"]], tab["valid"], alt)])
    for j, (ax, name) in enumerate(zip(axes[:2], ("surge u [m/s]", "sway v [m/s]"))):
        if reference is not None:
            R = quat_to_rot(reference[["qw", "qx", "qy", "qz"]] / np.linalg.norm(reference[["qw", "qx", "qy", "qz"]], axis=1,
                                                                                      keepdims=True))
            vb = np.einsum("nji,nj->ni", R, reference[["vn", "ve", "vd"]])
            ax.plot(reference.t, vb[:, j], "k-", lw=1.2, label="reference (body axes)")
        ax.plot(tab.t[~bad], v_body[~bad, j], ".", color="tab:blue", ms=2.5, label="DVL, accepted")
        ax.plot(tab.t[bad], np.clip(v_body[bad, j], -4, 4), "x", color="tab:red", ms=3, label="DVL, rejected")
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    axes[0].set_title(f"{ds.name}: DVL against the reference")
    ax = axes[2]
    ax.plot(tab.t, np.arange(1, len(tab) + 1), "k-", lw=1.0, label="DVL samples received")
    ax.plot(tab.t, np.cumsum(bad), "r-", lw=1.2, label=f"rejected (outliers): {int(bad.sum())} of {len(tab)}")
    ax.set_ylabel("accumulated count")
    ax.set_xlabel("time [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, path)
