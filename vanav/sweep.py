"""Sweeps that outgrow one machine: Monte Carlo over seeds and the paper's tuning, on Dask.

Both split into independent tasks (one simulated or recorded mission through one setting) that
run on a ``dask.distributed`` cluster -- a local one by default (one single-threaded worker
process per core), an existing one with ``scheduler="tcp://host:8786"`` -- or in this process
with ``scheduler="serial"``. Tasks are deterministic, so a Dask run and a serial run give the
same numbers for the same seeds (only the run times differ).

* :func:`montecarlo`: N seeds of a scenario through each backend: the NEES averaged over the
  seeds on a 1-s grid with its two-sided 95 % band (the consistency test the paper recommends,
  Section 2.5.5), and the spread of the RMSE.
* :func:`tune`: the paper's tuning (Section 2.5.5) as a coordinate search over the diagonal of
  Rd (DVL, tag position and tag heading 1-sigma; optionally the IMU densities behind Qd),
  minimising the position RMSE against the reference, then a consistency check (mean NEES in
  its band) on other missions. The best suite is written out.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vanav.compare import compare
from vanav.dataset import load
from vanav.errors import DataWarning, InputError
from vanav.evaluate import evaluate
from vanav.io.atomic import atomic_write
from vanav.plots import pyplot, save_figure
from vanav.run import BACKENDS, run
from vanav.sim import simulate
from vanav.sim.scenarios import SCENARIOS, get_scenario
from vanav.stats import nees_band
from vanav.suite import load_suite, save_suite

__all__ = ["montecarlo", "MonteCarloResult", "tune", "TuneResult", "TUNABLE", "run_tasks", "MissionSpec"]


# -- running tasks --------------------------------------------------------------------------------
#: how long a connection to an existing Dask scheduler may take before it is an error
SCHEDULER_TIMEOUT_S = 10.0


def _client(scheduler: str | None, workers: int | None):
    from dask.distributed import Client, LocalCluster  # dask loads only for a cluster run

    if scheduler:
        try:
            return Client(scheduler, timeout=SCHEDULER_TIMEOUT_S), None
        except ValueError as exc:
            raise InputError(f"--scheduler {scheduler}: not a scheduler address ({exc}; e.g. tcp://host:8786)") from None
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: no Dask scheduler answered within {SCHEDULER_TIMEOUT_S:g} s "
                             f"({type(exc).__name__})") from None
    if workers is not None and workers < 1:
        raise InputError(f"--workers {workers}: a local cluster needs at least one worker")
    # the dashboard on a free port (":0"): no warning about a busy 8787, its address printed
    cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                           dashboard_address="127.0.0.1:0")
    return Client(cluster), cluster


def run_tasks(fn, args: list[tuple], scheduler: str | None = None, workers: int | None = None,
              progress: bool = False, desc: str = "tasks") -> list:
    """``[fn(*a) for a in args]``, in this process (``scheduler="serial"``) or on Dask (a local
    cluster unless ``scheduler`` is an address); results in the order of ``args``."""
    bar = None
    if progress:
        bar = tqdm(total=len(args), desc=desc, unit="task")
    try:
        if scheduler == "serial":
            out = []
            for a in args:
                out.append(fn(*a))
                if bar is not None:
                    bar.update()
            return out
        from dask.distributed import as_completed  # dask loads only for a cluster run

        client, cluster = _client(scheduler, workers)
        link = getattr(client, "dashboard_link", None)
        if link:
            print(f"dask dashboard: {link}", file=sys.stderr)
        try:
            futures = [client.submit(fn, *a, pure=False) for a in args]
            index = {f.key: i for i, f in enumerate(futures)}
            out = [None] * len(args)
            for fut in as_completed(futures):
                out[index[fut.key]] = fut.result()
                if bar is not None:
                    bar.update()
            return out
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    finally:
        if bar is not None:
            bar.close()


# -- missions -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class MissionSpec:
    """A mission a task can make on any worker: a simulated scenario and seed, or a path."""

    scenario: str | None = None
    seed: int = 0
    path: str | None = None
    t_end: float | None = None  # cut the mission at this time (tests, quick looks)

    def load(self, suite=None):
        if self.path is not None:
            ds = load(self.path, suite=suite)
        else:
            ds = simulate(self.scenario, seed=self.seed)
        if self.t_end is not None:
            ds = ds.between(-math.inf, self.t_end)
        return ds

    @property
    def label(self) -> str:
        return f"{self.scenario}:{self.seed}" if self.path is None else Path(self.path).name

    @classmethod
    def parse(cls, text: str, seeds=(0,), t_end: float | None = None) -> list["MissionSpec"]:
        """A dataset path or bag, else a scenario name (``exp2``, or ``exp2:3`` for one seed)."""
        if os.path.exists(text):
            return [cls(path=text, t_end=t_end)]
        name, _, seed = text.partition(":")
        if name not in SCENARIOS:
            raise InputError(f"{text}: neither a dataset path nor a scenario ({', '.join(SCENARIOS)})")
        return [cls(name, int(seed), t_end=t_end)] if seed else [cls(name, int(s), t_end=t_end) for s in seeds]


def _quiet(fn):
    """A task's warnings stay inside it (a serial run shares the caller's filters: not changed)."""
    import functools

    @functools.wraps(fn)
    def task(*args):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return fn(*args)
    return task


# -- Monte Carlo -----------------------------------------------------------------------------------
METRICS = ("pos_rmse_m", "pos_p95_m", "pos_max_m", "yaw_rmse_deg", "yaw_max_deg", "vel_rmse_m_s", "nees_mean",
           "nees_in_band", "hpl_exceeded")


@_quiet
def _mc_task(spec: MissionSpec, backends: tuple, grid: np.ndarray) -> dict:
    """One seed through every backend: metrics, run times and the NEES on ``grid``."""
    ds = spec.load()
    cmp = compare(ds, backends)
    out = {}
    for b, res in cmp.results.items():
        rep = res.report
        k = np.clip(np.searchsorted(rep.t, grid), 0, rep.t.size - 1)
        out[b] = {"metrics": {m: float(rep.metrics[m]) for m in METRICS}, "run_time_s": res.run_time_s,
                  "nees": rep.nees[k].astype(float)}
    return out


@dataclass
class MonteCarloResult:
    scenario: str
    seeds: list
    backends: tuple
    grid: np.ndarray
    runs: list  # per seed: {backend: {"metrics", "run_time_s", "nees"}}

    def metric(self, backend: str, name: str) -> np.ndarray:
        return np.array([r[backend]["metrics"][name] for r in self.runs])

    def anees(self, backend: str) -> np.ndarray:
        return np.mean([r[backend]["nees"] for r in self.runs], axis=0)

    @property
    def band(self) -> tuple[float, float]:
        return nees_band(6, len(self.runs))

    def summary_rows(self) -> list[dict]:
        lo, hi = self.band
        rows = []
        for b in self.backends:
            rm = self.metric(b, "pos_rmse_m")
            a = self.anees(b)
            rows.append({"backend": b, "runs": len(self.runs), "rmse_mean_m": float(rm.mean()),
                         "rmse_std_m": float(rm.std(ddof=1)) if rm.size > 1 else 0.0, "rmse_min_m": float(rm.min()),
                         "rmse_max_m": float(rm.max()), "p95_mean_m": float(self.metric(b, "pos_p95_m").mean()),
                         "yaw_rmse_mean_deg": float(self.metric(b, "yaw_rmse_deg").mean()),
                         "anees_mean": float(a.mean()), "anees_in_band": float(np.mean((a >= lo) & (a <= hi))),
                         "hpl_exceeded": float(np.mean(self.metric(b, "hpl_exceeded"))),
                         "band_lo": lo, "band_hi": hi,
                         "consistent": bool(lo <= a.mean() <= hi),
                         "run_time_mean_s": float(np.mean([r[b]["run_time_s"] for r in self.runs]))})
        return rows

    def markdown(self) -> str:
        lo, hi = self.band
        lines = [f"Monte Carlo: {self.scenario}, {len(self.runs)} seeds ({self.seeds[0]}..{self.seeds[-1]}); "
                 f"average NEES (6 dof) over the seeds on a 1-s grid, 95 % band [{lo:.2f}, {hi:.2f}]", "",
                 "| backend | RMSE e_p mean [m] | std | min..max | 95% e_p mean [m] | RMSE e_psi mean [deg] | "
                 "ANEES mean | ANEES in band | consistent | hpl95 exceeded | run time [s] |",
                 "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in self.summary_rows():
            lines.append(f"| {r['backend']} | {r['rmse_mean_m']:.4f} | {r['rmse_std_m']:.4f} | {r['rmse_min_m']:.4f}.."
                         f"{r['rmse_max_m']:.4f} | {r['p95_mean_m']:.4f} | {r['yaw_rmse_mean_deg']:.3f} | "
                         f"{r['anees_mean']:.2f} | {100 * r['anees_in_band']:.0f}% | {'yes' if r['consistent'] else 'NO'} | "
                         f"{100 * r['hpl_exceeded']:.1f}% | {r['run_time_mean_s']:.2f} |")
        return "\n".join(lines)

    def write(self, folder) -> Path:
        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        rows = ["seed,backend," + ",".join(METRICS) + ",run_time_s"]
        for seed, r in zip(self.seeds, self.runs):
            for b in self.backends:
                m = r[b]["metrics"]
                rows.append(f"{seed},{b}," + ",".join(repr(m[k]) for k in METRICS) + f",{r[b]['run_time_s']!r}")
        with atomic_write(out / "montecarlo.csv", "w", encoding="utf-8", newline="\n") as fh:
            fh.write("\n".join(rows) + "\n")
        md = self.markdown()
        fig = _anees_figure(self, out / "anees.png")
        with atomic_write(out / "summary.md", "w", encoding="utf-8") as fh:
            fh.write(f"# {self.scenario}: Monte Carlo\n\n{md}\n\n![ANEES and RMSE spread]({fig.name})\n")
        return out / "summary.md"


def _anees_figure(res: MonteCarloResult, path) -> Path:
    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.5), gridspec_kw={"width_ratios": [2.2, 1]})
    lo, hi = res.band
    for i, b in enumerate(res.backends):
        ax.semilogy(res.grid, res.anees(b), color=f"C{i}", lw=1.0, label=b)
    ax.axhline(lo, color="k", ls=":", lw=0.8)
    ax.axhline(hi, color="k", ls=":", lw=0.8, label=f"95% band, {len(res.runs)} runs")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("average NEES (pos+att, 6 dof)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{res.scenario}: NEES averaged over {len(res.runs)} seeds")
    ax2.boxplot([res.metric(b, "pos_rmse_m") for b in res.backends])
    ax2.set_xticks(range(1, len(res.backends) + 1), list(res.backends))
    ax2.set_yscale("log")
    ax2.set_ylabel("RMSE e_p [m]")
    ax2.grid(True, alpha=0.3)
    ax2.set_title("RMSE spread over the seeds")
    return save_figure(fig, path)


def montecarlo(scenario: str, runs: int = 10, backends=BACKENDS, first_seed: int = 0,
               t_end: float | None = None, scheduler: str | None = None, workers: int | None = None,
               progress: bool = False) -> MonteCarloResult:
    """``runs`` seeds of ``scenario`` through each backend (see the module doc)."""
    sc = get_scenario(scenario)
    if runs < 2:
        raise InputError("montecarlo: --runs must be at least 2")
    if first_seed < 0:
        raise InputError(f"montecarlo: --first-seed {first_seed}: seeds are whole numbers >= 0")
    if t_end is not None and not t_end > 2.0:
        raise InputError(f"montecarlo: --t-end {t_end}: a mission of more than 2 s is needed")
    bad = [b for b in backends if b not in BACKENDS]
    if bad:
        raise InputError(f"unknown backend(s) {', '.join(bad)} (available: {', '.join(BACKENDS)})")
    seeds = list(range(first_seed, first_seed + runs))
    end = sc.duration if t_end is None else min(t_end, sc.duration)
    grid = np.arange(1.0, end - 1.0 + 1e-9, 1.0)
    args = [(MissionSpec(scenario, s, t_end=t_end), tuple(backends), grid) for s in seeds]
    out = run_tasks(_mc_task, args, scheduler, workers, progress, desc=f"monte carlo {scenario}")
    return MonteCarloResult(scenario, seeds, tuple(backends), grid, out)


# -- tuning ------------------------------------------------------------------------------------------
#: tunable diagonal entries: name -> (suite section, key, what it is)
TUNABLE = {
    "dvl": ("dvl", "sigma_m_s", "DVL velocity 1-sigma [m/s] (Rd)"),
    "tag_pos": ("tags", "sigma_pos_m", "tag-bundle position 1-sigma [m] (Rd)"),
    "tag_yaw": ("tags", "sigma_yaw_deg", "tag-bundle heading 1-sigma [deg] (Rd)"),
    "accel_noise": ("imu", "accel_noise_density", "accelerometer white-noise density (Qd)"),
    "gyro_noise": ("imu", "gyro_noise_density", "gyro white-noise density (Qd)"),
}


def _with_values(suite, values: dict):
    """The suite with the tuned entries set; tag aids then use the suite's Rd (the paper's
    fixed R), not the front end's covariance."""
    changes = {}
    for name, v in values.items():
        sec, key, _ = TUNABLE[name]
        cur = changes.get(sec, getattr(suite, sec))
        if cur is None:
            raise InputError(f"tune: the suite has no [{sec}] section to tune {key}")
        changes[sec] = dataclasses.replace(cur, **{key: float(v)})
    extra = dict(suite.extra)
    mekf = dict(extra.get("mekf", {}))
    graph = dict(extra.get("graph", {}))
    if any(TUNABLE[n][0] == "tags" for n in values):
        mekf["use_front_end_cov"] = False
        graph["use_front_end_cov"] = False
    extra["mekf"], extra["graph"] = mekf, graph
    return suite.replace(extra=extra, **changes)


@_quiet
def _tune_task(spec: MissionSpec, suite_path: str | None, values: dict, backend: str) -> dict:
    base = load_suite(suite_path) if suite_path else None
    ds = spec.load(base)
    ds = dataclasses.replace(ds, suite=_with_values(ds.suite, values))
    tr = run(ds, backend=backend)
    ref = ds.truth if ds.truth is not None else ds.rtk
    if ref is None:
        raise InputError(f"{spec.label}: no truth or RTK INS to tune against")
    m = evaluate(tr, ref).metrics
    return {"pos_rmse_m": m["pos_rmse_m"], "nees_mean": m["nees_mean"], "yaw_rmse_deg": m["yaw_rmse_deg"]}


@dataclass
class TuneResult:
    params: tuple
    start: dict
    best: dict
    best_rmse: float
    history: list = field(default_factory=list)  # (values, mean rmse, mean nees)
    check: dict = field(default_factory=dict)  # label -> metrics of the best on the check missions
    check_band: tuple = (math.nan, math.nan)
    suite: object = None
    edges: dict = field(default_factory=dict)  # parameter -> "largest" / "smallest": its best is on the range's edge

    @property
    def consistent(self) -> bool:
        if not self.check:
            return True
        mean = float(np.mean([c["nees_mean"] for c in self.check.values()]))
        return self.check_band[0] <= mean <= self.check_band[1]

    def markdown(self) -> str:
        lines = ["| parameter | start | best |", "|---|---|---|"]
        for p in self.params:
            edge = f" (the {self.edges[p]} value tried)" if p in self.edges else ""
            lines.append(f"| {p} ({TUNABLE[p][2]}) | {self.start[p]:.6g} | {self.best[p]:.6g}{edge} |")
        lines += ["", f"Best mean RMSE e_p on the tuning missions: {self.best_rmse:.4f} m "
                      f"({len(self.history)} settings evaluated)."]
        if self.check:
            mean = float(np.mean([c["nees_mean"] for c in self.check.values()]))
            lines += ["", f"Consistency check on {len(self.check)} other mission(s): mean NEES {mean:.2f}, 95 % band "
                          f"[{self.check_band[0]:.2f}, {self.check_band[1]:.2f}] -> "
                          f"{'consistent' if self.consistent else 'NOT consistent'}; mean RMSE e_p "
                          f"{np.mean([c['pos_rmse_m'] for c in self.check.values()]):.4f} m"]
        return "\n".join(lines)

    def write(self, folder) -> Path:
        out = Path(folder)
        out.mkdir(parents=True, exist_ok=True)
        rows = [",".join(self.params) + ",mean_rmse_m,mean_nees"]
        rows += [",".join(repr(float(v[p])) for p in self.params) + f",{r!r},{n!r}" for v, r, n in self.history]
        with atomic_write(out / "tune.csv", "w", encoding="utf-8", newline="\n") as fh:
            fh.write("\n".join(rows) + "\n")
        save_suite(self.suite, out / "best.suite.toml")
        with atomic_write(out / "summary.md", "w", encoding="utf-8") as fh:
            fh.write("# Tuning (Section 2.5.5)\n\n" + self.markdown() + "\n\nThe best suite: `best.suite.toml`.\n")
        return out / "best.suite.toml"


def tune(missions: list, check: list | None = None, params=("dvl", "tag_pos", "tag_yaw"),
         scales=(0.25, 0.5, 1.0, 2.0, 4.0), rounds: int = 2, backend: str = "mekf", suite_path: str | None = None,
         scheduler: str | None = None, workers: int | None = None, progress: bool = False) -> TuneResult:
    """Coordinate search over ``params`` (see :data:`TUNABLE`): each round tries every parameter
    at ``scales`` times its current value with the others held, keeps the best mean RMSE over
    ``missions`` (:class:`MissionSpec` s); then the best is checked on ``check``."""
    bad = [p for p in params if p not in TUNABLE]
    if bad or not params:
        raise InputError(f"tune: unknown parameter(s) {', '.join(bad) or '(none)'} (known: {', '.join(TUNABLE)})")
    if not missions:
        raise InputError("tune: no missions to tune on")
    if int(rounds) < 1:
        raise InputError(f"tune: --rounds {rounds}: at least one round")
    suite = missions[0].load(load_suite(suite_path) if suite_path else None).suite
    start = {}
    for p in params:
        sec, key, _ = TUNABLE[p]
        if getattr(suite, sec) is None:
            raise InputError(f"tune: the suite has no [{sec}] section to tune {key}")
        start[p] = float(getattr(getattr(suite, sec), key))
    cur = dict(start)
    history: list = []
    seen: dict = {}

    def evaluate_all(cands: list[dict]) -> list[float]:
        todo = [c for c in cands if tuple(sorted(c.items())) not in seen]
        args = [(m, suite_path, c, backend) for c in todo for m in missions]
        res = run_tasks(_tune_task, args, scheduler, workers, progress, desc="tuning") if args else []
        for i, c in enumerate(todo):
            rs = res[i * len(missions):(i + 1) * len(missions)]
            r = float(np.mean([x["pos_rmse_m"] for x in rs]))
            n = float(np.mean([x["nees_mean"] for x in rs]))
            seen[tuple(sorted(c.items()))] = r
            history.append((dict(c), r, n))
        return [seen[tuple(sorted(c.items()))] for c in cands]

    best_r = evaluate_all([cur])[0]
    for _ in range(max(1, rounds)):
        for p in params:
            cands = [dict(cur, **{p: cur[p] * s}) for s in scales]
            rs = evaluate_all(cands)
            i = int(np.argmin(rs))
            if rs[i] < best_r:
                best_r, cur = rs[i], cands[i]
    best_suite = _with_values(suite, cur)
    result = TuneResult(tuple(params), start, cur, best_r, history, suite=best_suite)
    for p in params:  # an optimum at the largest or smallest value tried may lie beyond the range searched
        tried = [v[p] for v, _, _ in history]
        lo, hi = min(tried), max(tried)
        if hi > lo and cur[p] in (lo, hi):
            side = "largest" if cur[p] == hi else "smallest"
            result.edges[p] = side
            warnings.warn(f"tune: the best {p} ({cur[p]:.6g} {TUNABLE[p][2]}) is the {side} value tried "
                          f"({lo:.6g}..{hi:.6g}): the optimum may lie beyond; tune again from best.suite.toml "
                          "(--suite) or with more --rounds", DataWarning, stacklevel=2)
    if check:
        args = [(m, suite_path, cur, backend) for m in check]
        res = run_tasks(_tune_task, args, scheduler, workers, progress, desc="check")
        result.check = {m.label: r for m, r in zip(check, res)}
        result.check_band = nees_band(6, len(check)) if len(check) > 1 else nees_band(6, 1)
    return result
