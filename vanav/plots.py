"""Figures (matplotlib, PNG). Each function draws one figure from library objects and writes it
atomically; nothing here computes navigation results."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from vanav.dataset import Dataset
from vanav.io.atomic import atomic_write
from vanav.models import TagBundleModel

__all__ = ["mission_overview"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def mission_overview(ds: Dataset, path: str | os.PathLike) -> Path:
    """Track with the tag bundle and accepted tag poses; speed; DVL bottom lock; tag distance."""
    plt = _pyplot()
    truth = ds.truth if ds.truth is not None else ds.rtk
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.1, 1]})
    ax = axes[0]
    if truth is not None:
        ax.plot(truth["e"], truth["n"], "k-", lw=1.2, label="truth track")
        ax.plot(truth["e"][0], truth["n"][0], "go", label="start")
    model = TagBundleModel.from_config(ds.suite.tags, ds.suite.camera) if ds.suite.tags else None
    if model is not None:
        tags = np.array([model.R_tag_n @ np.asarray(c) for c in model.layout.values()])
        ax.plot(tags[:, 1], tags[:, 0], "rs", ms=6, label="tags")
    status = ""
    if ds.tag_pose is not None and model is not None:
        tp = ds.tag_pose
        acc = np.array([model.reject_reason(r[1:4], int(r[8])) is None for r in tp.data])
        pts = np.array([model.body_pose(_rot(r[4:8]), r[1:4])[0] for r in tp.data])
        ax.plot(pts[acc, 1], pts[acc, 0], ".", color="tab:blue", ms=2, label="accepted tag poses (Alg. 1)")
        ax.plot(pts[~acc, 1], pts[~acc, 0], ".", color="tab:orange", ms=2, label="rejected tag poses")
        status = f", {int(acc.sum())}/{len(tp)} tag poses accepted"
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{ds.name}: track{status}")

    ax = axes[1]
    if truth is not None:
        v = np.linalg.norm(truth[["vn", "ve"]], axis=1)
        ax.plot(truth.t, v, "k-", lw=1, label="speed over ground [m/s]")
        ax.plot(truth.t, np.hypot(truth["n"], truth["e"]) / 10.0, "r-", lw=1, label="distance to reference tag [10 m]")
    if ds.dvl is not None:
        bad = ds.dvl["valid"] == 0
        ax.plot(ds.dvl.t[bad], np.full(int(bad.sum()), -0.2), "|", color="tab:red", ms=8, label="DVL without bottom lock")
    if model is not None:
        ax.axhline(model.d_thres / 10.0, color="r", ls=":", lw=1, label="d_thres")
    ax.set_xlabel("time [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("speed, tag distance and DVL bottom lock")
    return _save(fig, path)


def _save(fig, path) -> Path:
    """Write a figure as PNG, atomically, and release it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return path


def _rot(q):
    from vanav.geometry import quat_to_rot

    q = np.asarray(q, dtype=float)
    return quat_to_rot(q / math.sqrt(float(q @ q)))


def error_figure(runs: dict, path: str | os.PathLike, title: str = "") -> Path:
    """The paper's Figs.: e_p (41) and e_psi (42) over time with 3-sigma bounds, and the NEES.

    ``runs`` maps a label to ``(trajectory, report)`` (a :class:`vanav.evaluate.Report`).
    """
    from vanav.stats import chi2_ppf

    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    for i, (label, (tr, rep)) in enumerate(runs.items()):
        color = f"C{i}"
        k = np.clip(np.searchsorted(tr.t, rep.t), 0, len(tr) - 1)
        s_h = np.hypot(tr.sigma[k, 0], tr.sigma[k, 1])
        axes[0].plot(rep.t, rep.e_p, color=color, lw=1.2, label=f"{label}: e_p")
        axes[0].plot(rep.t, 3 * s_h, color=color, lw=0.8, ls="--", label=f"{label}: 3 sigma")
        axes[1].plot(rep.t, np.degrees(rep.e_psi), color=color, lw=1.2, label=f"{label}: e_psi")
        axes[1].plot(rep.t, 3 * np.degrees(tr.sigma[k, 8]), color=color, lw=0.8, ls="--")
        axes[1].plot(rep.t, -3 * np.degrees(tr.sigma[k, 8]), color=color, lw=0.8, ls="--")
        axes[2].semilogy(rep.t, np.maximum(rep.nees, 1e-3), color=color, lw=0.6, alpha=0.8, label=f"{label}: NEES")
        dr = tr.mode[k] == "dead-reckoning"
        if np.any(dr):
            axes[0].fill_between(rep.t, 0, 1, where=dr, transform=axes[0].get_xaxis_transform(), color=color, alpha=0.06)
    axes[0].axhline(1.0, color="k", lw=0.8, ls=":", label="DNV 1 m")
    axes[0].set_ylabel("horizontal error e_p [m]")
    axes[0].set_yscale("symlog", linthresh=0.1)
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
    return _save(fig, path)
