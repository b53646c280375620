"""The paper's figures on the simulated scenarios: e_p (41) and e_psi (42) for every mission.

For exp1-s1/s2/s3 (DVL + gyro open loop) and exp2 / exp2-dropout (tag-aided recovery), over
several seeds: RMSE, 95th percentile and maximum of the horizontal error, heading RMSE and
maximum, mean NEES (position + attitude, 6 dof). Writes e_p / e_psi / NEES figures of seed 0.

    python benchmarks/bench_scenarios.py [--seeds 5] [-o bench-out]
    python benchmarks/bench_scenarios.py --dead-reckoning --seeds 10

``--dead-reckoning``: the nearest-neighbour DVL hold (Algorithm 2) against the paper's proposed
constant-acceleration model (``[mekf] dead_reckoning``), same seeds: RMSE, drift, mean NEES and
its share in band.

``--dvl-only``: DVL-only missions (exp1-s3) started with a 0.02 rad/s gyro-bias sigma, with the
simulator's gyro biases (1e-4 rad/s) and with large ones (5e-3 rad/s): roll/pitch error and the
NEES of attitude and gyro bias (3 dof each) under the dead-reckoning rules -- dead reckoning
once the biases are known (``dr_max_gyro_bias_sigma``, the default), at once (the former rule),
and never (``dead_reckoning = "off"``: the DVL always fused).

    python benchmarks/bench_scenarios.py --dvl-only --seeds 5

``--integrity``: is ``hpl95_m`` a 95 % bound and is ``trust_s`` the time it keeps? Over many
seeds on Dask (a local cluster), per scenario: the share of samples whose horizontal error
exceeds ``hpl95_m`` (honest: 5 %), and, from an instant ``t_a`` on, the median predicted
``trust_s`` for a limit -- at the present velocity, and along the scenario's plan (its surge
and heading as commanded, ``vanav.sim.plan``) -- against the time at which the 95th percentile
(over the seeds) of the true error reaches that limit, and the time at which the median bound
itself reaches it (what a perfect prediction of the bound would give). Writes
``integrity.png``: error, bound and trust time against time.

    python benchmarks/bench_scenarios.py --integrity --seeds 50

``--beams``: beam-level DVL on ``exp1-partial-lock`` (single beams lose lock in bursts) and
``exp1-shoal`` (single beams lose lock where they meet a rock shoal's flanks too steeply), each
ping some beams lost used beam by beam (``[dvl] partial_lock = "beams"``) against the paper's
all-beam rule (``"drop"``), same seeds, for the MEKF's default dead reckoning, the MEKF with the
DVL always fused, and the fixed-lag smoother: pings lost, RMSE, drift, NEES, NIS per dof.

    python benchmarks/bench_scenarios.py --beams --seeds 10

``--harbor``: the whole-harbor mission ``harbor-tour`` (three docks 160-177 m apart along a quay,
one tag bundle each, ``[[tags.bundle]]``; a bow and a stern camera, ``[[camera]]``), every
backend and the MEKF with the bow camera alone, several seeds on Dask: the 95th percentile of
the horizontal error while within 20 m of any bundle (goal: under DNV's 1 m), for each leg
between docks its length, the largest error on it and that error per distance, and the largest
error while leaving the last dock bow first (its tags behind the vehicle). Writes
``harbor-tour-errors.png`` (seed 0).

    python benchmarks/bench_scenarios.py --harbor --seeds 10
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import vanav
from vanav.filters import MekfConfig, stream_mekf
from vanav.plots import error_figure

SCENARIOS = ("exp1-s1", "exp1-s2", "exp1-s3", "exp2", "exp2-dropout")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("-o", "--output", default="bench-out")
    ap.add_argument("--dead-reckoning", action="store_true", help="compare the DVL hold and constant acceleration")
    ap.add_argument("--dvl-only", action="store_true", help="attitude and bias on DVL-only missions, per rule")
    ap.add_argument("--integrity", action="store_true", help="hpl95_m exceedance and trust_s against the truth")
    ap.add_argument("--beams", action="store_true", help="partial-lock pings beam by beam against the all-beam rule")
    ap.add_argument("--harbor", action="store_true", help="harbor-tour: error near the docks, drift between them")
    args = ap.parse_args()
    if args.harbor:
        return harbor(args.seeds, Path(args.output))
    if args.beams:
        return beams(args.seeds)
    if args.integrity:
        return integrity(args.seeds, Path(args.output))
    if args.dead_reckoning:
        return dead_reckoning(args.seeds)
    if args.dvl_only:
        return dvl_only(args.seeds)
    out = Path(args.output)
    keys = ("pos_rmse_m", "pos_p95_m", "pos_max_m", "yaw_rmse_deg", "yaw_max_deg", "nees_mean")
    print(f"MEKF on the simulated scenarios, mean over {args.seeds} seeds (min..max)")
    print("| scenario | RMSE e_p [m] | 95% e_p [m] | max e_p [m] | RMSE e_psi [deg] | max e_psi [deg] | mean NEES |")
    print("|---|---|---|---|---|---|---|")
    for name in SCENARIOS:
        rows = []
        for seed in range(args.seeds):
            ds = vanav.simulate(name, seed=seed)
            tr = vanav.run(ds)
            rep = vanav.evaluate(tr, ds.truth)
            rows.append([rep.metrics[k] for k in keys])
            if seed == 0:
                error_figure({"mekf": (tr, rep)}, out / f"{name}-errors.png", title=name)
        a = np.array(rows)
        cells = [f"{m:.3f} ({lo:.2f}..{hi:.2f})" for m, lo, hi in zip(a.mean(0), a.min(0), a.max(0))]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print(f"figures in {out}/")


def dead_reckoning(seeds: int) -> None:
    keys = ("pos_rmse_m", "pos_max_m", "drift_pct", "nees_mean", "nees_in_band")
    print(f"MEKF dead reckoning: DVL hold vs constant acceleration, mean over {seeds} seeds (same seeds)")
    print("| scenario | dead_reckoning | RMSE e_p [m] | max e_p [m] | drift [%] | mean NEES | NEES in band |")
    print("|---|---|---|---|---|---|---|")
    for name in ("exp1-s1", "exp1-s2", "exp1-s3", "exp2-dropout"):
        rows = {dr: [] for dr in ("propagate", "constant-acceleration")}
        for seed in range(seeds):
            ds = vanav.simulate(name, seed=seed)
            for dr, acc in rows.items():
                m = vanav.evaluate(vanav.run(ds, config=MekfConfig(dead_reckoning=dr)), ds.truth).metrics
                acc.append([m[k] for k in keys])
        for dr, acc in rows.items():
            a = np.mean(acc, axis=0)
            print(f"| {name} | {dr} | {a[0]:.3f} | {a[1]:.3f} | {a[2]:.2f} | {a[3]:.2f} | {100 * a[4]:.0f}% |", flush=True)


def dvl_only(seeds: int) -> None:
    import dataclasses

    from vanav import geometry as g
    from vanav.sim import SensorSettings

    rules = {"bias known (default)": MekfConfig(), "at once (former)": MekfConfig(dr_max_gyro_bias_sigma=10.0),
             "never (off)": MekfConfig(dead_reckoning="off")}
    print(f"DVL-only exp1-s3, gyro-bias sigma 0.02 rad/s at the start, mean over {seeds} seeds")
    print("| true gyro biases | dead reckoning | max roll/pitch error [deg] | attitude NEES (3) | gyro-bias NEES (3) | time dead reckoning |")
    print("|---|---|---|---|---|---|")
    for b0 in (1e-4, 5e-3):
        rows = {r: [] for r in rules}
        for seed in range(seeds):
            ds = vanav.simulate("exp1-s3", seed=seed, settings=SensorSettings(gyro_bias0_sigma=b0))
            ini = ds.suite.initial_state
            ds = dataclasses.replace(ds, suite=ds.suite.replace(initial_state=dataclasses.replace(ini, sigma_b_gyro=0.02)))
            tr = ds.truth
            for rule, cfg in rules.items():
                res = list(stream_mekf(ds, cfg, every=250))
                i = np.clip(np.searchsorted(tr.t, [r[0] for r in res]), 0, len(tr) - 1)
                X, P = np.array([r[1] for r in res]), np.array([r[2] for r in res])
                q = tr[["qw", "qx", "qy", "qz"]][i]
                rp = np.degrees(np.abs(g.quat_to_euler(X[:, 9:13]) - g.quat_to_euler(q)))[:, :2].max()
                dth = g.quat_log(g.quat_mul(g.quat_conj(X[:, 9:13]), q))
                eb = tr[["bgx", "bgy", "bgz"]][i] - X[:, 13:16]
                na = np.einsum("ni,ni->n", dth, np.linalg.solve(P[:, 9:12, 9:12], dth[..., None])[..., 0]).mean()
                nb = np.einsum("ni,ni->n", eb, np.linalg.solve(P[:, 12:15, 12:15], eb[..., None])[..., 0]).mean()
                rows[rule].append((rp, na, nb, np.mean([r[3] == "dead-reckoning" for r in res])))
        for rule, v in rows.items():
            a = np.mean(v, axis=0)
            print(f"| {b0:g} rad/s | {rule} | {a[0]:.2f} | {a[1]:.1f} | {a[2]:.1f} | {100 * a[3]:.0f}% |", flush=True)


#: scenario -> (instant t_a the trust time is predicted from [s], limit [m]): the tag dropout's
#: dead reckoning, and the DVL-only missions once settled, with limits they reach
INTEGRITY_CASES = {"exp2-dropout": (112.0, (0.05, 0.1)), "exp1-s1": (10.0, (0.3, 0.5)), "exp1-s2": (10.0, (0.3, 0.5)),
                   "exp1-s3": (10.0, (0.3, 0.5))}


def _integrity_task(name: str, seed: int, t_a: float, limits: tuple) -> dict:
    # imports here: Dask ships this function by value, and the vanav package object does not pickle
    import warnings

    import numpy as np

    import vanav
    import vanav.sim
    from vanav.integrity import IntegrityConfig

    warnings.simplefilter("ignore")
    ds = vanav.simulate(name, seed=seed)
    tr = vanav.run(ds)
    rep = vanav.evaluate(tr, ds.truth)
    k = np.searchsorted(tr.t, rep.t - 1e-9).clip(0, len(tr) - 1)
    hpl = tr.hpl95[k]
    sec = np.searchsorted(rep.t, np.arange(np.ceil(rep.t[0]), rep.t[-1]))  # 1-Hz rows for the figure
    out = {"exceeded": int(np.sum(rep.e_p > hpl)), "n": int(hpl.size), "t": rep.t[sec], "e_p": rep.e_p[sec], "hpl": hpl[sec]}
    plan = vanav.sim.plan(name)  # the manoeuvre as commanded: surge and heading, no waves
    for limit in limits:
        trust, _ = tr.predict_integrity(tr.integrity_model[0], IntegrityConfig(limit_m=limit))
        along, _ = tr.predict_integrity(tr.integrity_model[0], IntegrityConfig(limit_m=limit), plan=plan)
        j = np.searchsorted(tr.t, t_a)
        out[limit] = (float(trust[j]), trust[k][sec], float(along[j]), along[k][sec])
    return out


def integrity(seeds: int, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vanav.sweep import run_tasks

    args = [(name, seed, *INTEGRITY_CASES[name]) for name in INTEGRITY_CASES for seed in range(seeds)]
    res = run_tasks(_integrity_task, args, progress=True, desc="missions")
    print(f"MEKF integrity over {seeds} seeds per scenario (Dask, local cluster)")
    print("| scenario | hpl95_m exceeded | t_a [s] | limit [m] | p95 error reaches the limit after | trust_s at t_a (median), "
          "present velocity | ratio | along the plan | ratio | the bound itself (median) reaches it after | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    fig, axes = plt.subplots(len(INTEGRITY_CASES), 1, figsize=(9, 2.6 * len(INTEGRITY_CASES)), squeeze=False)
    for ax, name in zip(axes[:, 0], INTEGRITY_CASES):
        mine = [r for a, r in zip(args, res) if a[0] == name]
        t_a, limits = INTEGRITY_CASES[name]
        share = sum(r["exceeded"] for r in mine) / sum(r["n"] for r in mine)
        m = min(len(r["t"]) for r in mine)
        t = mine[0]["t"][:m]
        e95 = np.percentile(np.array([r["e_p"][:m] for r in mine]), 95, axis=0)
        ax.plot(t, e95, "k", lw=1.2, label="95th percentile of the true error")
        for r in mine[:5]:
            ax.plot(t, r["e_p"][:m], color="0.75", lw=0.6)
        ax.plot(t, np.median([r["hpl"][:m] for r in mine], axis=0), "C0", lw=1.2, label="hpl95_m (median)")
        ax.axvline(t_a, color="0.5", ls=":", lw=0.8)
        title = []
        for limit in limits:
            reach = np.flatnonzero((t >= t_a) & (e95 >= limit))
            t_true = float(t[reach[0]] - t_a) if reach.size else float("inf")
            t_pred = float(np.median([r[limit][0] for r in mine]))
            t_plan = float(np.median([r[limit][2] for r in mine]))
            # what a perfect prediction of the bound would give: when the median hpl95_m itself
            # reaches the limit (a miss there is the bound's sharpness, not the prediction's)
            h50 = np.median([r["hpl"][:m] for r in mine], axis=0)
            own = np.flatnonzero((t >= t_a) & (h50 >= limit))
            t_own = float(t[own[0]] - t_a) if own.size else float("inf")
            print(f"| {name} | {100 * share:.1f} % | {t_a:g} | {limit:g} | {t_true:.1f} s | {t_pred:.1f} s | {t_pred / t_true:.2f} "
                  f"| {t_plan:.1f} s | {t_plan / t_true:.2f} | {t_own:.1f} s | {t_own / t_true:.2f} |")
            ax.axhline(limit, color="C3", ls="--", lw=0.8)
            title.append(f"{limit:g} m: {t_plan:.0f} s (plan), {t_pred:.0f} s (present velocity), {t_true:.0f} s (truth)")
        ax.set_title(f"{name}, hpl95_m exceeded {100 * share:.1f} %; trust_s from t = {t_a:g} s for\n" + "; ".join(title),
                     fontsize=8)
        ax.set_ylabel("horizontal [m]")
        tw = ax.twinx()
        tw.plot(t, np.median([r[limits[-1]][1][:m] for r in mine], axis=0), "C2", lw=0.8, ls=":")
        tw.plot(t, np.median([r[limits[-1]][3][:m] for r in mine], axis=0), "C2", lw=1.0)
        tw.set_ylabel(f"trust_s [s], {limits[-1]:g} m:\nplan, present velocity (dots)", color="C2", fontsize=8)
        tw.set_yscale("log")
    axes[0, 0].legend(fontsize=7, loc="upper left")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "integrity.png", dpi=110)
    print(f"figure: {out / 'integrity.png'}")



def _beam_task(seed: int, partial_lock: str, how: str, scenario: str = "exp1-partial-lock") -> dict:
    import dataclasses
    import warnings

    import numpy as np

    import vanav
    from vanav.filters import MekfConfig

    warnings.simplefilter("ignore")
    ds = vanav.simulate(scenario, seed=seed)
    ds = dataclasses.replace(ds, suite=ds.suite.replace(dvl=dataclasses.replace(ds.suite.dvl, partial_lock=partial_lock)))
    if how == "fixed-lag":
        tr = vanav.run(ds, "fixed-lag")
    else:
        tr = vanav.run(ds, config=MekfConfig.from_suite(ds.suite) if how == "mekf" else MekfConfig(dead_reckoning="off"))
    m = vanav.evaluate(tr, ds.truth).metrics
    c = tr.stats.streams["dvl"]
    nis = {k: float(np.mean(v.value) / v.dim) for k, v in tr.nis.items() if k in ("dvl", "dvl_beam") and len(v.value)}
    return {"lost": c.rejected.get("no_bottom_lock", 0), "beam_pings": c.beam_pings, "total": c.total,
            "rmse": m["pos_rmse_m"], "drift": m["drift_pct"], "nees": m["nees_mean"], **{f"nis_{k}": v for k, v in nis.items()}}


def beams(seeds: int) -> None:
    from vanav.sweep import run_tasks

    hows = {"mekf": "MEKF, dead reckoning (default)", "mekf-fused": "MEKF, DVL always fused", "fixed-lag": "fixed-lag smoother"}
    scenarios = ("exp1-partial-lock", "exp1-shoal")
    args = [(seed, mode, how, sc) for sc in scenarios for how in hows for mode in ("drop", "beams") for seed in range(seeds)]
    res = run_tasks(_beam_task, args, progress=True, desc="missions")
    print(f"mean over {seeds} seeds (same seeds): all-beam rule -> beam by beam")
    print("| scenario | backend | pings lost | used as beams | RMSE e_p [m] | drift [%] | mean NEES (6 dof) | NIS/dof DVL | NIS/dof beam |")
    print("|---|---|---|---|---|---|---|---|---|")
    for sc, (how, label) in ((sc, item) for sc in scenarios for item in hows.items()):
        def mean(mode, key):
            vals = [r.get(key, np.nan) for a, r in zip(args, res) if a[1] == mode and a[2] == how and a[3] == sc]
            return float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else float("nan")
        tot = mean("drop", "total")
        print(f"| {sc} | {label} | {100 * mean('drop', 'lost') / tot:.1f} % -> {100 * mean('beams', 'lost') / tot:.1f} % | "
              f"{mean('beams', 'beam_pings'):.0f} | {mean('drop', 'rmse'):.3f} -> {mean('beams', 'rmse'):.3f} | "
              f"{mean('drop', 'drift'):.3f} -> {mean('beams', 'drift'):.3f} | {mean('drop', 'nees'):.2f} -> {mean('beams', 'nees'):.2f} | "
              f"{mean('drop', 'nis_dvl'):.2f} -> {mean('beams', 'nis_dvl'):.2f} | {mean('beams', 'nis_dvl_beam'):.2f} |")


def _harbor_task(seed: int, backend: str) -> dict:
    import dataclasses
    import warnings

    import numpy as np

    import vanav
    from vanav.evaluate import dock_metrics
    from vanav.measurements import tag_model

    warnings.simplefilter("ignore")
    ds = vanav.simulate("harbor-tour", seed=seed)
    if backend == "mekf-bow":  # the bow camera alone, as the paper's vehicle
        ds = dataclasses.replace(ds, tag_pose=ds.tag_pose.mask(ds.tag_pose["camera"] == 0))
    tr = vanav.run(ds, backend.split("-bow")[0])
    rep = vanav.evaluate(tr, ds.truth)
    c = tr.stats.streams.get("tags")
    late = rep.t > 585.0  # leaving dock B bow first: its tags behind, in the stern camera's view
    return {"metrics": rep.metrics, "docks": dock_metrics(rep, ds.truth, tag_model(ds)),
            "leaving_max_m": float(np.max(rep.e_p[late])),
            "tag_rejected": dict(c.rejected) if c else {}, "tag_total": c.total if c else 0,
            "figure": (tr, rep) if seed == 0 else None}


def harbor(seeds: int, out: Path) -> None:
    from vanav.sweep import run_tasks

    backends = ("mekf", "mekf-bow", "fixed-lag", "batch")
    args = [(seed, be) for be in backends for seed in range(seeds)]
    res = run_tasks(_harbor_task, args, progress=True, desc="missions")
    print(f"harbor-tour (10 min, three docks), mean over {seeds} seeds (worst seed in brackets)")
    print("| backend | p95 e_p within 20 m of a bundle [m] | RMSE e_p [m] | mean NEES | hpl95_m exceeded | "
          "leg A->B: max e_p [m] (drift %) | leg B->C | leg C->B | leaving B: max e_p [m] |")
    print("|---|---|---|---|---|---|---|---|---|")
    figs = {}
    for be in backends:
        rs = [r for a, r in zip(args, res) if a[1] == be]
        near = np.array([r["docks"]["near_p95_m"] for r in rs])
        m = {k: np.array([r["metrics"][k] for r in rs]) for k in ("pos_rmse_m", "nees_mean", "hpl_exceeded")}
        legs = []
        for j in range(3):
            e = np.array([r["docks"]["legs"][j]["max_error_m"] if len(r["docks"]["legs"]) > j else np.nan for r in rs])
            d = np.array([r["docks"]["legs"][j]["drift_pct"] if len(r["docks"]["legs"]) > j else np.nan for r in rs])
            legs.append(f"{np.nanmean(e):.3f} ({np.nanmean(d):.2f} %)")
        leaving = np.array([r["leaving_max_m"] for r in rs])
        print(f"| {be} | {near.mean():.3f} ({near.max():.3f}) | {m['pos_rmse_m'].mean():.3f} | {m['nees_mean'].mean():.2f} | "
              f"{100 * m['hpl_exceeded'].mean():.1f} % | " + " | ".join(legs) + f" | {leaving.mean():.3f} |")
        if be != "mekf-bow":
            figs[be] = next(r["figure"] for a, r in zip(args, res) if a[1] == be and a[0] == 0) if seeds else None
    r0 = res[0]
    print("legs (seed 0): " + "; ".join(f"{leg['from']} -> {leg['to']} {leg['distance_m']:.0f} m" for leg in r0["docks"]["legs"]))
    print(f"tag poses (seed 0): {r0['tag_total']}, rejected {r0['tag_rejected']}")
    for be in backends:
        by = np.array([[r["docks"]["near_p95_by_bundle"][k] for k in sorted(r["docks"]["near_p95_by_bundle"])]
                       for a, r in zip(args, res) if a[1] == be])
        names = sorted(r0["docks"]["near_p95_by_bundle"])
        print(f"{be}: p95 e_p near each dock (mean over seeds): "
              + ", ".join(f"{n} {v:.3f} m" for n, v in zip(names, by.mean(axis=0))))
    if seeds:
        error_figure({k: v for k, v in figs.items() if v is not None}, out / "harbor-tour-errors.png", title="harbor-tour")
        print(f"figure in {out}/harbor-tour-errors.png")


if __name__ == "__main__":
    main()
