"""Backend comparison: one mission through several backends, judged side by side.

``vanav.compare(ds)`` runs the backends (default: MEKF, fixed-lag, batch -- the batch starts from
the MEKF run), evaluates each against the reference (``truth.csv``, else the RTK INS) and
collects per backend: horizontal position RMSE, 95th percentile (against DNV's 1 m at 95 %) and
maximum; heading RMSE and maximum; velocity RMSE; mean NEES and the share of time inside the
two-sided 95 % chi-square band; NIS per sensor (mean, and the share inside its band); rejected
measurements per sensor (acceptance rules and gates); run time and times real time.
:meth:`Comparison.write` writes the table as Markdown and CSV, the figures and one report page.
"""

from __future__ import annotations

import csv
import html
import io
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vanav import plots
from vanav.dataset import Dataset, load
from vanav.errors import InputError
from vanav.evaluate import Report, evaluate
from vanav.io.atomic import atomic_write
from vanav.run import BACKENDS, run
from vanav.runstats import NisSeries
from vanav.stats import chi2_ppf
from vanav.trajectory import Trajectory

__all__ = ["compare", "Comparison", "BackendResult", "nis_summary"]


def nis_summary(nis: dict[str, NisSeries]) -> dict:
    """Per sensor: ``(mean NIS, share inside the two-sided 95 % band of its dimension, n)``."""
    out = {}
    for name, series in sorted(nis.items()):
        v = np.asarray(series.value, dtype=float)
        v = v[np.isfinite(v)]
        if v.size == 0:
            continue
        lo, hi = chi2_ppf(0.025, series.dim), chi2_ppf(0.975, series.dim)
        out[name] = (float(np.mean(v)), float(np.mean((v >= lo) & (v <= hi))), int(v.size))
    return out


@dataclass
class BackendResult:
    """One backend's estimate of the mission, its evaluation and its table row."""

    backend: str
    traj: Trajectory
    report: Report | None
    run_time_s: float
    row: dict = field(default_factory=dict)


def _row(res: BackendResult, duration: float) -> dict:
    m = res.report.metrics if res.report is not None else {}
    row = {"backend": res.backend}
    for key in ("pos_rmse_m", "pos_p95_m", "pos_max_m", "yaw_rmse_deg", "yaw_max_deg", "vel_rmse_m_s", "nees_mean",
                "nees_in_band", "hpl_exceeded"):
        row[key] = m.get(key, math.nan)
    row["dnv_1m_95"] = m.get("dnv_1m_95", None)
    row["run_time_s"] = res.run_time_s
    row["x_real_time"] = duration / res.run_time_s if res.run_time_s > 0 else math.inf
    for sensor, (mean, share, n) in nis_summary(res.traj.nis).items():
        row[f"nis_{sensor}"] = mean
        row[f"nis_{sensor}_in_band"] = share
    for stream, c in res.traj.stats.rejections().items():
        row[f"rejected_{stream}"] = sum(v for k, v in c.items() if k != "total")
        row[f"total_{stream}"] = c["total"]
    return row


@dataclass
class Comparison:
    """The backends' results on one dataset (in run order)."""

    dataset: Dataset
    results: dict
    reference_name: str = "truth"
    reference: object = None  # a reference given apart from the dataset (else its truth or RTK INS)

    @property
    def rows(self) -> list[dict]:
        return [r.row for r in self.results.values()]

    def markdown(self) -> str:
        """The comparison table (Markdown)."""
        head = ["backend", "RMSE e_p [m]", "95% e_p [m]", "DNV 1 m@95%", "max e_p [m]", "RMSE e_psi [deg]",
                "max e_psi [deg]", "RMSE v [m/s]", "mean NEES", "NEES in band", "NIS per sensor (in band)",
                "rejected", "run time [s]", "x real time"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for res in self.results.values():
            r = res.row
            nis = ", ".join(f"{k} {v[0]:.2f} ({100 * v[1]:.0f}%)" for k, v in nis_summary(res.traj.nis).items())
            rej = ", ".join(f"{s} {r[f'rejected_{s}']}/{r[f'total_{s}']}" for s in ("dvl", "tags", "gnss", "position")
                            if f"rejected_{s}" in r)
            dnv = "-" if r["dnv_1m_95"] is None else ("yes" if r["dnv_1m_95"] else "no")
            lines.append(
                f"| {r['backend']} | {r['pos_rmse_m']:.3f} | {r['pos_p95_m']:.3f} | {dnv} | {r['pos_max_m']:.3f} | "
                f"{r['yaw_rmse_deg']:.3f} | {r['yaw_max_deg']:.3f} | {r['vel_rmse_m_s']:.3f} | {r['nees_mean']:.2f} | "
                f"{100 * r['nees_in_band']:.0f}% | {nis or '-'} | {rej or '-'} | {r['run_time_s']:.2f} | "
                f"{r['x_real_time']:.0f} |")
        return "\n".join(lines)

    def csv(self) -> str:
        """One row per backend, every metric a column (NaN where it does not apply)."""
        keys: list[str] = []
        for r in self.rows:
            keys += [k for k in r if k not in keys]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(keys)
        for r in self.rows:
            w.writerow(["" if r.get(k) is None else (repr(float(r[k])) if isinstance(r.get(k), (float, np.floating))
                                                     else r.get(k, "")) for k in keys])
        return buf.getvalue()

    def __str__(self) -> str:
        lines = [f"{self.dataset.name}: {self.dataset.duration:.1f} s, against {self.reference_name}"]
        w = max(len(b) for b in self.results) + 2
        lines.append(f"{'backend':<{w}}{'RMSE e_p':>10}{'95% e_p':>10}{'max e_p':>10}{'RMSE psi':>10}{'RMSE v':>9}"
                     f"{'NEES':>8}{'in band':>9}{'time [s]':>10}{'x RT':>8}")
        for r in self.rows:
            lines.append(f"{r['backend']:<{w}}{r['pos_rmse_m']:>9.3f}m{r['pos_p95_m']:>9.3f}m{r['pos_max_m']:>9.3f}m"
                         f"{r['yaw_rmse_deg']:>8.3f}deg{r['vel_rmse_m_s']:>9.3f}{r['nees_mean']:>8.2f}"
                         f"{100 * r['nees_in_band']:>8.0f}%{r['run_time_s']:>10.2f}{r['x_real_time']:>8.0f}")
        return "\n".join(lines)

    def write(self, folder: str | os.PathLike, figures: bool = True, trajectories: bool = True,
              title: str | None = None) -> Path:
        """``comparison.md``, ``comparison.csv``, the figures, each backend's trajectory and
        ``report.md`` / ``report.html`` (the page to open); returns the report's path."""

        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        md = self.markdown()
        with atomic_write(out / "comparison.md", "w", encoding="utf-8") as fh:
            fh.write(md + "\n")
        with atomic_write(out / "comparison.csv", "w", encoding="utf-8", newline="") as fh:
            fh.write(self.csv())
        if trajectories:
            for name, res in self.results.items():
                res.traj.save(out / name)
                for vname, variant in res.traj.variants.items():
                    variant.save(out / name / vname)
        figs = []
        if figures:
            ref = self._reference()
            figs.append(("The mission: track, tag poses, speed, tag distance and DVL bottom lock",
                         plots.mission_overview(self.dataset, out / "overview.png")))
            runs = {n: (r.traj, r.report) for n, r in self.results.items() if r.report is not None}
            if runs:
                figs.append(("Errors e_p (41), e_psi (42) with 3-sigma bounds, and NEES with its 95 % band",
                             plots.error_figure(runs, out / "errors.png", title=title or self.dataset.name)))
            figs.append(("Track and heading, with the tag-acceptance transitions (Algorithm 1)",
                         plots.track_figure(self.dataset, {n: r.traj for n, r in self.results.items()}, ref,
                                            out / "track.png")))
            if self.dataset.dvl is not None:
                figs.append(("Surge and sway: reference vs DVL; accumulated DVL outliers",
                             plots.dvl_figure(self.dataset, ref, out / "dvl.png")))
        return _write_report(self, out, md, figs, title)

    def _reference(self):
        if self.reference is not None:
            return self.reference
        return self.dataset.truth if self.dataset.truth is not None else self.dataset.rtk


def _write_report(cmp: Comparison, out: Path, md: str, figs: list, title: str | None) -> Path:
    ds = cmp.dataset
    title = title or f"vanav comparison: {ds.name}"
    desc = ds.suite.dataset.description or ""
    lines = [f"# {title}", "", desc, "",
             f"Mission: {ds.duration:.1f} s; reference: {cmp.reference_name}. Errors: horizontal position e_p (41), "
             "heading e_psi (42); NEES of position and attitude (6 dof) with the share of time inside its two-sided "
             "95 % band; NIS per sensor (post-fit residuals for the smoothers); rejected = acceptance rules and gates.",
             "", md, "", "```", ds.summary(), "```", ""]
    for caption, path in figs:
        lines += [f"## {caption}", "", f"![{caption}]({path.name})", ""]
    page = "\n".join(lines)
    with atomic_write(out / "report.md", "w", encoding="utf-8") as fh:
        fh.write(page)
    with atomic_write(out / "report.html", "w", encoding="utf-8") as fh:
        fh.write(_html(title, desc, cmp, figs))
    return out / "report.md"


def _html(title: str, desc: str, cmp: Comparison, figs: list) -> str:
    rows = cmp.markdown().splitlines()
    head = [c.strip() for c in rows[0].strip("|").split("|")]
    body = [[c.strip() for c in r.strip("|").split("|")] for r in rows[2:]]
    t = ["<table>", "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    t += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body]
    t.append("</table>")
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
             "font-size:13px}td,th{border:1px solid #ccc;padding:3px 6px}img{max-width:100%}</style></head><body>",
             f"<h1>{html.escape(title)}</h1><p>{html.escape(desc)}</p>", *t,
             f"<pre>{html.escape(cmp.dataset.summary())}</pre>"]
    for caption, path in figs:
        parts.append(f"<h2>{html.escape(caption)}</h2><img src='{html.escape(path.name)}' alt='{html.escape(caption)}'>")
    parts.append("</body></html>")
    return "\n".join(parts)


def compare(data, backends=BACKENDS, suite=None, configs: dict | None = None, progress: bool = False,
            reference=None, reference_name: str = "") -> Comparison:
    """Run ``backends`` on a dataset (or a path to a dataset directory or bag) and evaluate them.

    ``configs`` maps a backend to its ``config=`` (a MekfConfig or GraphConfig). The batch is
    initialised from the MEKF run when both are compared. Needs a reference: ``reference`` (a
    table of the ``truth`` stream's columns on the dataset's clock), else the dataset's truth or
    RTK INS.
    """
    ds = data if isinstance(data, Dataset) else load(data, suite=suite)
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or not backends:
        raise InputError(f"unknown backend(s) {', '.join(unknown) or '(none given)'} (available: {', '.join(BACKENDS)})")
    ref = reference if reference is not None else ds.truth if ds.truth is not None else ds.rtk
    if ref is None:
        raise InputError(f"{ds.name}: nothing to compare against (no truth.csv and no RTK INS; give a reference)")
    configs = configs or {}
    results: dict[str, BackendResult] = {}
    order = sorted(backends, key=lambda b: 0 if b == "mekf" else 1)  # the MEKF first: it starts the batch
    it = order
    if progress:
        it = tqdm(order, desc="backends", unit="backend", leave=False)
    for b in it:
        opts = {}
        if b in configs:
            opts["config"] = configs[b]
        if b == "batch" and "mekf" in results:
            opts["init"] = results["mekf"].traj
        t0 = time.perf_counter()
        tr = run(ds, backend=b, **opts)
        wall = time.perf_counter() - t0
        if b == "batch" and "init" in opts:
            wall += results["mekf"].run_time_s  # the batch's cost includes the run that starts it
        try:
            rep = evaluate(tr, ref)
        except InputError:
            rep = None
        res = BackendResult(b, tr, rep, wall)
        res.row = _row(res, ds.duration)
        results[b] = res
    results = {b: results[b] for b in backends}
    name = reference_name or ("truth" if ds.truth is not None and ds.truth is not ds.rtk else "RTK INS")
    added = next((r.report.metrics["reference_cov"] for r in results.values() if r.report is not None
                  and r.report.metrics.get("reference_cov")), "")
    if added:  # say which reference, and that its own error is in the NEES
        name += f" (its reported covariance added to the NEES: {added})"
    return Comparison(ds, results, name, reference)

