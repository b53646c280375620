"""The factor graphs' tag factors on rendered camera frames: corners, bundle pose, 6-DoF pose.

For ``exp1-s3`` with its camera (180 s: from 50 m in to 3.5 m off the bundle, out to 15 m, in
again and away to 56 m), every camera frame of each seed is rendered (:mod:`vanav.sim.render`)
and read by vanav's front end, so that the bundle poses (PnP, ``tag_pose``) and the corners
(``tag_detections``) come from the same detections; the simulated tag streams are replaced by
them. Then the MEKF (bundle poses, Algorithm 1), the fixed-lag smoother and the batch smoother
with each ``[graph] tag_factor``. Per band of distance from the vehicle to the bundle's centre,
over the instants with a detection within the last 0.5 s: RMSE of the horizontal error ``e_p``
(eq. 41) and of the heading error ``e_psi`` (eq. 42), and the mean 6-dof NEES; the gain of the
corners over the MEKF at 15-30 m, where the PnP pose is weak (and beyond Algorithm 1's 20 m).
The frames are rendered and detected on Dask (a local cluster), a few chunks per seed.

Speed (same process, same missions): the batch and fixed-lag wall times with each factor, as
ratios against the bundle-pose factor's, and the real-time factor (median of ``--repeat``).

    python benchmarks/bench_tag_factors.py [--seeds 2] [--repeat 3] [--figure benchmarks/figures/tag-factors.png]
        [--cache DIR]

``--speed-only``: the speed alone, on the simulated mission's own tag streams (seed 0: 1412
bundle poses, ~3900 tags' corners), without rendering.

``--cache DIR``: the detected streams of each seed are kept in ``DIR/seed-N`` (a dataset
directory's ``tag_pose.csv`` and ``tag_detections.csv``) and read from there on the next run.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
import warnings

import numpy as np

SCENARIO = "exp1-s3"
BANDS = ((3.0, 6.0), (6.0, 10.0), (10.0, 15.0), (15.0, 20.0), (20.0, 30.0))
KINDS = ("bundle-pose", "full-pose", "corners")


def _detect_chunk(seed: int, t0: float, t1: float):
    """Render and detect the frames of ``[t0, t1)``: ``(pose columns, rows, corner columns, rows, counts)``."""
    import vanav
    from vanav.sim.render import mission_frames
    from vanav.vision.frontend import detect_poses

    suite = vanav.simulate(SCENARIO, seed=seed, with_tags=True).suite
    frames = ((t, img, f"{t:.3f}") for t, img in mission_frames(SCENARIO, suite, t0, t1, seed=seed))
    corners: list = []
    table, counts = detect_poses(frames, suite, corners=corners)
    return table.columns, table.data, corners[0].columns, corners[0].data, str(counts)


def rendered_mission(seed: int, chunks):
    """The simulated mission with its tag streams replaced by the front end's on rendered frames."""
    import vanav
    from vanav.streams import Table

    ds = vanav.simulate(SCENARIO, seed=seed, with_tags=True)
    parts = [c for c in chunks if c[0] == seed]
    parts.sort(key=lambda c: c[1])
    pc, cc = parts[0][2][0], parts[0][2][2]
    poses = Table(pc, np.concatenate([p[2][1] for p in parts]))
    corners = Table(cc, np.concatenate([p[2][3] for p in parts]))
    return dataclasses.replace(ds, tag_pose=poses, tag_detections=corners)


def _bands(ds, tr):
    """Per distance band ``(n, RMSE e_p, RMSE e_psi [deg], mean NEES)`` of ``tr``'s rows that have
    a detection within the last 0.5 s."""
    import vanav
    from vanav.models import TagSite

    r = vanav.evaluate(tr, ds.truth)
    centre = TagSite.from_suite(ds.suite).tag_points_n().mean(axis=0)
    p = np.column_stack([np.interp(r.t, ds.truth.t, ds.truth[c]) for c in ("n", "e", "d")])
    dist = np.linalg.norm((p - centre)[:, :2], axis=1)
    td = np.unique(ds.tag_detections.t)
    j = np.searchsorted(td, r.t, side="right") - 1
    seen = (j >= 0) & (r.t - td[np.maximum(j, 0)] <= 0.5)
    out = []
    for a, b in BANDS:
        m = seen & (dist >= a) & (dist < b)
        if not m.any():
            out.append((0, np.nan, np.nan, np.nan))
            continue
        out.append((int(m.sum()), float(np.sqrt(np.mean(r.e_p[m] ** 2))),
                    float(np.degrees(np.sqrt(np.mean(r.e_psi[m] ** 2)))), float(np.nanmean(r.nees[m]))))
    return out


def accuracy(missions, figure: str | None):
    from vanav.filters import run_mekf
    from vanav.graph import GraphConfig, run_batch, run_fixed_lag

    names = ["MEKF (bundle pose)", "fixed-lag bundle-pose", "fixed-lag corners"] + [f"batch {k}" for k in KINDS]
    acc = {n: [] for n in names}
    for ds in missions:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mekf = run_mekf(ds)
            runs = {"MEKF (bundle pose)": mekf,
                    "fixed-lag bundle-pose": run_fixed_lag(ds, GraphConfig(tag_factor="bundle-pose")),
                    "fixed-lag corners": run_fixed_lag(ds, GraphConfig(tag_factor="corners"))}
            for k in KINDS:
                runs[f"batch {k}"] = run_batch(ds, GraphConfig(tag_factor=k), init=mekf)
        for n in names:
            acc[n].append(_bands(ds, runs[n]))
    print(f"\n{SCENARIO}, rendered frames, {len(missions)} seed(s): per distance band (instants with a detection "
          "within 0.5 s): RMSE e_p [m] / RMSE e_psi [deg] / mean NEES (6 dof)")
    print("| estimator | " + " | ".join(f"{a:g}-{b:g} m" for a, b in BANDS) + " |")
    print("|---|" + "---|" * len(BANDS))
    table = {}
    for n in names:
        cells = []
        for i in range(len(BANDS)):
            rows = [a[i] for a in acc[n] if a[i][0] > 0]
            if not rows:
                cells.append("-")
                table.setdefault(n, []).append((np.nan, np.nan, np.nan))
                continue
            w = np.array([r[0] for r in rows], dtype=float)
            ep = float(np.sqrt(np.sum(w * np.array([r[1] for r in rows]) ** 2) / w.sum()))
            eh = float(np.sqrt(np.sum(w * np.array([r[2] for r in rows]) ** 2) / w.sum()))
            ne = float(np.sum(w * np.array([r[3] for r in rows])) / w.sum())
            table.setdefault(n, []).append((ep, eh, ne))
            cells.append(f"{ep:.3f} / {eh:.3f} / {ne:.1f}")
        print(f"| {n} | " + " | ".join(cells) + " |")
    far = [i for i, (a, b) in enumerate(BANDS) if a >= 15.0]
    for ref in ("MEKF (bundle pose)", "batch bundle-pose"):
        for n in ("batch corners", "fixed-lag corners"):
            g = [table[ref][i][0] / table[n][i][0] for i in far]
            print(f"e_p at 15-30 m: {ref} / {n} = " + ", ".join(f"{x:.1f}x" for x in g))
    if figure:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib import pyplot as plt

        from vanav.plots import save_figure

        mid = [0.5 * (a + b) for a, b in BANDS]
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
        for n in names:
            v = np.array(table[n])
            for ax, col in zip(axes, range(3)):
                ax.plot(mid, v[:, col], "o-", ms=3, lw=1.2, label=n)
        for ax, lab in zip(axes, ("RMSE e_p [m]", "RMSE e_psi [deg]", "mean NEES (6 dof)")):
            ax.set_xlabel("distance to the bundle [m]")
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3)
        for ax in axes:
            ax.set_yscale("log")
        axes[2].axhline(6.0, color="0.5", ls=":", lw=0.8)
        axes[0].legend(fontsize=7)
        fig.suptitle(f"{SCENARIO} on rendered frames: tag factors by distance", fontsize=10)
        fig.tight_layout()
        save_figure(fig, figure)
        print(f"figure: {figure}")


def speed(ds, repeat: int):
    from vanav.filters import run_mekf
    from vanav.graph import GraphConfig, run_batch, run_fixed_lag

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mekf = run_mekf(ds)
        n_frames = np.unique(ds.tag_detections.t).size
        print(f"\nspeed on {SCENARIO} ({ds.duration:.0f} s, {n_frames} frames with tags, {len(ds.tag_detections)} tags' "
              f"corners), median of {repeat}")
        print("| factor | batch [s] | ratio | fixed-lag [s] | ratio | fixed-lag x real time |")
        print("|---|---|---|---|---|---|")
        short = ds.between(60.0, 75.0)
        for k in KINDS:  # warm: every kernel and code path once, on a short piece
            run_batch(short, GraphConfig(tag_factor=k), init=run_mekf(short))
            run_fixed_lag(short, GraphConfig(tag_factor=k))
        base = None
        for k in KINDS:
            tb, tf = [], []
            for _ in range(max(1, repeat)):
                t0 = time.perf_counter()
                run_batch(ds, GraphConfig(tag_factor=k), init=mekf)
                tb.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                run_fixed_lag(ds, GraphConfig(tag_factor=k))
                tf.append(time.perf_counter() - t0)
            b, f = statistics.median(tb), statistics.median(tf)
            base = base or (b, f)
            print(f"| {k} | {b:.2f} | {b / base[0]:.2f} | {f:.2f} | {f / base[1]:.2f} | {ds.duration / f:.0f}x |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--chunks", type=int, default=6, help="rendering chunks per seed (Dask tasks)")
    ap.add_argument("--figure", default=None)
    ap.add_argument("--cache", default=None, help="keep (and reuse) each seed's detected streams here")
    ap.add_argument("--speed-only", action="store_true",
                    help="only the speed, on the simulated mission's own tag streams (no rendering)")
    args = ap.parse_args()
    if args.speed_only:
        import vanav

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = vanav.simulate(SCENARIO, seed=0, with_tags=True)
        speed(ds, args.repeat)
        return
    from pathlib import Path

    import vanav
    from vanav.io import read_stream, write_stream
    from vanav.streams import STREAMS
    from vanav.sweep import run_tasks

    cache = Path(args.cache) if args.cache else None
    names = ("tag_pose", "tag_detections")
    todo = [s for s in range(args.seeds)
            if cache is None or not all((cache / f"seed-{s}" / STREAMS[n].filename).exists() for n in names)]
    T = vanav.simulate(SCENARIO, seed=0, with_tags=True).duration
    edges = np.linspace(0.0, T + 1e-6, args.chunks + 1)
    tasks = [(s, float(a), float(b)) for s in todo for a, b in zip(edges[:-1], edges[1:])]
    res = run_tasks(_detect_chunk, tasks, progress=True, desc="render+detect") if tasks else []
    chunks = [(s, a, r) for (s, a, _), r in zip(tasks, res)]
    missions = []
    for s in range(args.seeds):
        if s in todo:
            ds = rendered_mission(s, chunks)
            if cache is not None:
                (cache / f"seed-{s}").mkdir(parents=True, exist_ok=True)
                for n in names:
                    write_stream(cache / f"seed-{s}" / STREAMS[n].filename, getattr(ds, n), STREAMS[n])
        else:
            ds = vanav.simulate(SCENARIO, seed=s, with_tags=True)
            ds = dataclasses.replace(ds, **{n: read_stream(cache / f"seed-{s}" / STREAMS[n].filename, STREAMS[n])[0]
                                            for n in names})
        missions.append(ds)
    for s, ds in enumerate(missions):
        print(f"seed {s}: {len(ds.tag_pose)} bundle poses, {len(ds.tag_detections)} tags' corners in "
              f"{np.unique(ds.tag_detections.t).size} frames")
    accuracy(missions, args.figure)
    speed(missions[0], args.repeat)


if __name__ == "__main__":
    main()
