"""The ``vanav`` command line. It parses arguments and calls the library; nothing else.

Exit status: 0 success, 2 bad input (one line naming the file, row, column, topic or key),
1 internal failure.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vanav.compare import compare
from vanav.dataset import load, resolve_suite
from vanav.errors import DataWarning, InputError
from vanav.evaluate import evaluate
from vanav.io import is_bag, read_stream, write_stream
from vanav.io.atomic import atomic_write
from vanav.io.outputs import claim_bag, claim_dataset_dir, claim_output_dir, record_outputs, written_by_vanav
from vanav.plots import mission_overview
from vanav.run import BACKENDS, check_backend_settings, run
from vanav.sim import list_scenarios, simulate
from vanav.streams import STREAMS
from vanav.suite import save_suite
from vanav.sweep import MissionSpec, montecarlo, tune
from vanav.trajectory import load_trajectory, write_tum

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def _cmd_simulate(args) -> int:
    if args.list:
        for name, desc in list_scenarios():
            print(f"{name:14s} {desc}")
        return EXIT_OK
    if not args.scenario or not args.output:
        raise InputError("vanav simulate: give a SCENARIO and -o OUT (or --list)")
    if args.seed < 0:
        raise InputError(f"vanav simulate: --seed {args.seed}: a seed is a whole number >= 0")
    if args.format == "dir":
        claim_dataset_dir(args.output, args.force)
    else:
        from vanav.io.bag import bag_path, write_bag  # rosbags loads only for bags

        target = claim_bag(bag_path(args.output, args.format), args.force)
        suite_path = Path(str(target) + ".suite.toml")
        if os.path.lexists(suite_path) and not (args.force and written_by_vanav(suite_path.parent, suite_path.name)):
            raise InputError(f"{suite_path}: exists; vanav does not overwrite it (choose another path"
                             f"{'' if args.force else ', or --force to replace what vanav wrote'})")
    t0, t1 = args.images_between if args.images_between else (0.0, None)
    if args.images_between and not (0.0 <= t0 < t1 and np.isfinite(t1)):
        raise InputError(f"vanav simulate: --images-between {t0:g} {t1:g}: give 0 <= T0 < T1 seconds")
    ds = simulate(args.scenario, seed=args.seed)
    if args.images_between and t0 >= ds.duration:
        raise InputError(f"vanav simulate: --images-between {t0:g} {t1:g}: the mission ends at {ds.duration:g} s")
    if args.format == "dir":
        out = ds.save(args.output, overwrite=args.force)
    else:
        frames = None
        if args.images:
            from vanav.sim.render import mission_frames  # cv2 loads only for images

            frames = mission_frames(args.scenario, ds.suite, t0, t1, seed=args.seed, progress=sys.stderr.isatty())
        out = write_bag(ds, target, args.format, images=frames, overwrite=args.force)
        save_suite(ds.suite, suite_path)
        record_outputs(suite_path.parent, [suite_path.name])
        print(f"wrote {suite_path} (the simulated suite; pass it with --suite)")
    print(ds.summary())
    print(f"wrote {out}")
    if args.images and args.format == "dir":
        from vanav.sim.render import render_mission  # cv2 loads only for images

        folder = Path(args.output) / "images"
        n = render_mission(args.scenario, ds.suite, folder, t0, t1, seed=args.seed, progress=sys.stderr.isatty())
        print(f"wrote {n} camera frames and index.csv to {folder} (vanav detect {folder} -o OUT)")
    elif args.images:
        print(f"the camera frames are on {ds.suite.topics.images} (sensor_msgs/Image, mono8) in {out}")
    return EXIT_OK


def _cmd_detect(args) -> int:
    from vanav.vision.frontend import count_frames, detect_poses, image_source  # cv2 loads here

    claim_output_dir(args.output, DETECT_OUTPUTS)
    suite = resolve_suite(args.input, args.suite, what="camera and tag bundle")
    frames = image_source(args.input, args.topic or suite.topics.images, suite.dataset.t0_ns, suite.topics.imu)
    table, counts = detect_poses(frames, suite, progress=sys.stderr.isatty(), total=count_frames(args.input))
    if len(table) == 0:
        raise InputError(f"{args.input}: no frame gave a bundle pose ({counts}); nothing written")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    write_stream(out / "tag_pose.csv", table, STREAMS["tag_pose"])
    record_outputs(out, DETECT_OUTPUTS)
    print(counts)
    print(f"wrote {out / 'tag_pose.csv'} ({len(table)} bundle poses with covariance)")
    return EXIT_OK


def _cmd_info(args) -> int:
    ds = load(args.input, suite=args.suite)
    check_backend_settings(ds.suite)
    print(ds.summary())
    return EXIT_OK


def _load_quiet(path, suite=None):
    """Load a dataset, printing its recoverable faults as warnings on stderr."""

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DataWarning)
        ds = load(path, suite=suite)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    return ds


def _run_summary(tr) -> str:
    return tr.stats.summary(tr.t, tr.mode)


#: what each command writes into its output folder (each replaced only when vanav wrote it)
RUN_OUTPUTS = ("trajectory.csv", "trajectory.tum", "truth.tum", "odometry", "odometry.bag", "smoothed")
DETECT_OUTPUTS = ("tag_pose.csv",)
COMPARE_OUTPUTS = ("comparison.md", "comparison.csv", "report.md", "report.html", "errors.png", "track.png", "dvl.png",
                   *BACKENDS)
MONTECARLO_OUTPUTS = ("montecarlo.csv", "anees.png", "summary.md")
TUNE_OUTPUTS = ("tune.csv", "best.suite.toml", "summary.md")
DEMO_SCENARIOS = ("exp2", "exp2-dropout")
DEMO_OUTPUTS = ("report.md", *DEMO_SCENARIOS, *(f"{n}-overview.png" for n in DEMO_SCENARIOS))


def _cmd_run(args) -> int:
    claim_output_dir(args.output, RUN_OUTPUTS)
    ds = load(args.input, suite=args.suite)
    print(f"running {args.backend} on {ds.name} ({ds.duration:.1f} s)", file=sys.stderr)
    tr = run(ds, backend=args.backend, progress=sys.stderr.isatty())
    out = Path(args.output)
    # everything else first, trajectory.csv (the file readers open) last: an interrupt leaves no
    # folder that looks complete
    for name, variant in tr.variants.items():  # e.g. the fixed-lag smoother's smoothed trajectory
        variant.save(out / name)
        print(f"wrote {out / name / 'trajectory.csv'} ({variant.backend})")
    if is_bag(args.input):
        from vanav.io.bag import write_odometry  # rosbags loads only for bags

        fmt = "bag1" if str(args.input).endswith(".bag") else "bag2"
        odo = write_odometry({args.backend: tr}, out / "odometry", fmt, overwrite=True)
        print(f"wrote {odo} (nav_msgs/Odometry on /vanav/{args.backend.replace('-', '_')}/odometry)")
    if ds.truth is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_tum(out / "truth.tum", ds.truth.t, ds.truth[["n", "e", "d"]], ds.truth[["qw", "qx", "qy", "qz"]], ds.t0_ns)
    csv, tum = tr.save(out)
    record_outputs(out, RUN_OUTPUTS)
    print(_run_summary(tr))
    if ds.truth is not None:
        reference = "the RTK INS" if ds.truth is ds.rtk else "truth"
        print(f"against {reference}:")
        print(evaluate(tr, ds.truth))
    print(f"wrote {csv} and {tum}")
    return EXIT_OK


def _cmd_eval(args) -> int:
    tr = load_trajectory(args.trajectory)
    ref_path = Path(args.truth)
    if ref_path.is_dir():
        ref_path = ref_path / "truth.csv"
    ref, faults = read_stream(ref_path, STREAMS["truth"])
    for fl in faults:
        print(f"warning: {fl.message()}", file=sys.stderr)
    print(evaluate(tr, ref))
    return EXIT_OK


def _backends(text: str) -> tuple:
    names = tuple(b.strip() for b in text.split(",") if b.strip())
    bad = [b for b in names if b not in BACKENDS]
    if bad or not names:
        raise InputError(f"--backends: unknown backend(s) {', '.join(bad) or '(none)'} (available: {', '.join(BACKENDS)})")
    return names


def _cmd_compare(args) -> int:
    claim_output_dir(args.output, COMPARE_OUTPUTS)
    ds = load(args.input, suite=args.suite)
    print(f"comparing {', '.join(_backends(args.backends))} on {ds.name} ({ds.duration:.1f} s)", file=sys.stderr)
    cmp = compare(ds, _backends(args.backends), progress=sys.stderr.isatty())
    print(cmp)
    report = cmp.write(args.output)
    record_outputs(args.output, COMPARE_OUTPUTS)
    print(f"wrote {report} (and report.html), comparison.md, comparison.csv, the figures and each backend's trajectory")
    return EXIT_OK


def _cmd_sweep_montecarlo(args) -> int:
    claim_output_dir(args.output, MONTECARLO_OUTPUTS)
    res = montecarlo(args.scenario, args.runs, _backends(args.backends), args.first_seed, args.t_end,
                     "serial" if args.serial else args.scheduler, args.workers, progress=not args.quiet)
    print(res.markdown())
    print(f"wrote {res.write(args.output)}, montecarlo.csv and anees.png")
    record_outputs(args.output, MONTECARLO_OUTPUTS)
    return EXIT_OK


def _cmd_sweep_tune(args) -> int:
    claim_output_dir(args.output, TUNE_OUTPUTS)
    if args.seeds < 1 or args.first_seed < 0:
        raise InputError(f"vanav sweep tune: --seeds {args.seeds} --first-seed {args.first_seed}: "
                         "at least one seed, seeds are whole numbers >= 0")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    missions = MissionSpec.parse(args.input, seeds, args.t_end)
    if args.check:
        check = [m for c in args.check for m in MissionSpec.parse(c, seeds, args.t_end)]
    elif missions[0].path is None:  # a scenario: check on the next seeds
        n = args.first_seed + args.seeds
        check = [MissionSpec(missions[0].scenario, s, t_end=args.t_end) for s in range(n, n + 3)]
    else:
        check = []
    params = tuple(p.strip() for p in args.params.split(",") if p.strip())
    res = tune(missions, check, params, rounds=args.rounds, backend=args.backend, suite_path=args.suite,
               scheduler="serial" if args.serial else args.scheduler, workers=args.workers, progress=not args.quiet)
    print(res.markdown())
    print(f"wrote {res.write(args.output)}, tune.csv and summary.md")
    record_outputs(args.output, TUNE_OUTPUTS)
    return EXIT_OK


def _cmd_demo(args) -> int:
    out = claim_output_dir(args.output, DEMO_OUTPUTS)
    out.mkdir(parents=True, exist_ok=True)
    scenarios = list(DEMO_SCENARIOS)
    lines = ["# vanav demo: the paper's experiment 2, simulated, through every backend", "",
             "Each mission is estimated by the MEKF (the real-time path), the fixed-lag smoother (iSAM2, its "
             "online output) and the full-batch smoother (started from the MEKF run). Errors against the "
             "simulated truth: horizontal position e_p (41), heading e_psi (42); NEES of position and attitude "
             "(6 dof) with the share of time inside its 95 % band; NIS per sensor (post-fit for the smoothers); "
             "rejected measurements by the acceptance rules (Algorithm 1, DVL bottom lock).", ""]
    tables = []
    with tqdm(total=1 + 2 * len(scenarios), desc="demo", unit="step", disable=args.quiet) as bar:
        # compile (or load from the cache) the compiled cores first, so the speed columns are the backends'
        warm = simulate("exp2", seed=args.seed).between(40.0, 42.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DataWarning)
            for b in BACKENDS:
                run(warm, backend=b)
        bar.update()
        for name in scenarios:
            ds = simulate(name, seed=args.seed)
            ds.save(out / name, overwrite=True)  # the demo's own folder, rerun
            overview = mission_overview(ds, out / f"{name}-overview.png")
            bar.update()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DataWarning)
                cmp = compare(ds, BACKENDS)
            cmp.write(out / name / "comparison", title=f"{name}: {ds.suite.dataset.description}")
            bar.update()
            tables.append((name, cmp))
            lines += [f"## {name}", "", ds.suite.dataset.description, "", cmp.markdown(), "",
                      f"![{name} overview]({overview.name})", "",
                      f"![{name} errors]({name}/comparison/errors.png)", "",
                      f"![{name} track]({name}/comparison/track.png)", "",
                      f"![{name} DVL]({name}/comparison/dvl.png)", "",
                      f"Full page: [{name}/comparison/report.html]({name}/comparison/report.html)", ""]
    for name, cmp in tables:
        print(f"\n{cmp}")
    with atomic_write(out / "report.md", "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines))
    record_outputs(out, DEMO_OUTPUTS)
    print(f"\nwrote {out / 'report.md'} with figures, the simulated datasets and each backend's trajectory "
          f"(one page per mission: {out}/<mission>/comparison/report.html)")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vanav", description="Visual-acoustic navigation for small USVs in harbors")
    p.add_argument("--debug", action="store_true", help="show the traceback of internal errors")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="simulate the paper's harbor experiment and write a report")
    d.add_argument("-o", "--output", default="vanav-demo", help="output folder (default: ./vanav-demo)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=_cmd_demo)

    s = sub.add_parser("simulate", help="write a simulated mission as a dataset directory")
    s.add_argument("scenario", nargs="?", help="scenario name (see --list)")
    s.add_argument("-o", "--output", help="output dataset directory")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--format", choices=["dir", "bag1", "bag2", "mcap"], default="dir",
                   help="dataset directory, ROS1 bag, ROS2 sqlite3 bag or ROS2 MCAP bag")
    s.add_argument("--list", action="store_true", help="list the scenarios")
    s.add_argument("--force", action="store_true",
                   help="replace OUT if it is a vanav dataset or bag (never anything else)")
    s.add_argument("--images", action="store_true", help="also render the left camera's frames (OUT/images)")
    s.add_argument("--images-between", nargs=2, type=float, metavar=("T0", "T1"),
                   help="render only the frames between T0 and T1 seconds")
    s.set_defaults(func=_cmd_simulate)

    dt = sub.add_parser("detect", help="camera images (folder or bag topic) -> tag_pose.csv with covariance")
    dt.add_argument("input", help="image folder (index.csv or times in the file names) or ROS bag")
    dt.add_argument("-o", "--output", required=True, help="output folder for tag_pose.csv")
    dt.add_argument("--suite", help="suite.toml with [camera] and [tags] (default: next to the input, else the paper's)")
    dt.add_argument("--topic", help="image topic in a bag (default: [topics] images)")
    dt.set_defaults(func=_cmd_detect)

    r = sub.add_parser("run", help="estimate a mission with one backend; writes trajectory.csv and trajectory.tum")
    r.add_argument("input", help="dataset directory or ROS bag (.bag, ROS2 folder, .mcap)")
    r.add_argument("--backend", default="mekf", choices=list(BACKENDS))
    r.add_argument("--suite", help="suite.toml to use instead of the dataset's")
    r.add_argument("-o", "--output", required=True, help="output folder")
    r.set_defaults(func=_cmd_run)

    c = sub.add_parser("compare", help="one mission through several backends: table, figures and a report")
    c.add_argument("input", help="dataset directory or ROS bag with truth.csv or an RTK INS")
    c.add_argument("-o", "--output", required=True, help="output folder")
    c.add_argument("--backends", default=",".join(BACKENDS), help=f"comma-separated (default: {','.join(BACKENDS)})")
    c.add_argument("--suite", help="suite.toml to use instead of the dataset's")
    c.set_defaults(func=_cmd_compare)

    w = sub.add_parser("sweep", help="Monte Carlo and tuning sweeps on Dask (a local cluster by default)")
    wsub = w.add_subparsers(dest="sweep", required=True)
    for name, helptext in (("montecarlo", "N seeds of a scenario through each backend: ANEES with its band, RMSE spread"),
                           ("tune", "the paper's tuning: a search over the diagonal of Rd (and Qd), best suite written")):
        q = wsub.add_parser(name, help=helptext)
        if name == "montecarlo":
            q.add_argument("scenario", help="scenario name (vanav simulate --list)")
            q.add_argument("--runs", type=int, default=10, help="number of seeds (default 10)")
            q.add_argument("--backends", default=",".join(BACKENDS))
            q.set_defaults(func=_cmd_sweep_montecarlo)
        else:
            q.add_argument("input", help="dataset directory or bag, or a scenario name (exp2, exp2:3 for one seed)")
            q.add_argument("--seeds", type=int, default=2, help="seeds of a scenario to tune on (default 2)")
            q.add_argument("--check", nargs="*", help="missions for the consistency check (default: the next 3 seeds)")
            q.add_argument("--params", default="dvl,tag_pos,tag_yaw",
                           help="dvl, tag_pos, tag_yaw (Rd), accel_noise, gyro_noise (Qd); comma-separated")
            q.add_argument("--rounds", type=int, default=2)
            q.add_argument("--backend", default="mekf", choices=list(BACKENDS))
            q.add_argument("--suite", help="suite.toml to use instead of the datasets'")
            q.set_defaults(func=_cmd_sweep_tune)
        q.add_argument("-o", "--output", required=True, help="output folder")
        q.add_argument("--first-seed", type=int, default=0)
        q.add_argument("--t-end", type=float, default=None, help="cut each mission at this time [s]")
        q.add_argument("--scheduler", help="address of an existing Dask scheduler (default: a local cluster)")
        q.add_argument("--workers", type=int, default=None, help="local cluster workers (default: one per core)")
        q.add_argument("--serial", action="store_true", help="run in this process, without Dask")
        q.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    e = sub.add_parser("eval", help="the metrics of one estimate against a reference")
    e.add_argument("trajectory", help="trajectory.csv or the folder holding it")
    e.add_argument("truth", help="truth.csv (t,n,e,d,vn,ve,vd,qw,qx,qy,qz) or a dataset directory")
    e.set_defaults(func=_cmd_eval)

    i = sub.add_parser("info", help="validate a dataset directory and summarise it")
    i.add_argument("input")
    i.add_argument("--suite", help="suite.toml to use instead of the dataset's")
    i.set_defaults(func=_cmd_info)
    return p


def _warning_line(seen: set):
    """Warnings on stderr as ``warning: MESSAGE``, one line each, each message once."""
    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message)
        if text not in seen:
            seen.add(text)
            print(f"warning: {text}", file=sys.stderr)
    return show


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` is, or was caused by, an interrupt (Ctrl-C inside an extension module's
    import surfaces as an ImportError raised during the KeyboardInterrupt)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status (0 success, 2 bad input, 1 internal, 130 interrupted)."""
    debug = False
    try:
        args = build_parser().parse_args(argv)
        debug = args.debug
        with warnings.catch_warnings():
            warnings.simplefilter("always", DataWarning)
            warnings.showwarning = _warning_line(set())
            return args.func(args)
    except InputError as exc:
        print(f"vanav: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("vanav: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # an internal failure: one line, the traceback on request
        if _interrupted(exc):
            print("vanav: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        if debug:
            raise
        print(f"vanav: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


def _terminate(signum, frame):
    raise KeyboardInterrupt


def entry() -> None:
    """The ``vanav`` console script: :func:`main`, with SIGTERM handled as Ctrl-C. An interrupted
    run ends the process at once after its one line: every output is written to a temporary file
    and renamed only when complete (removed on the interrupt), so nothing is left to finalise, and
    skipping the interpreter's teardown avoids crashes in native threads (GTSAM, numba, Dask)."""
    signal.signal(signal.SIGTERM, _terminate)
    rc = main()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the work is done: an interrupt now changes nothing
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if rc == EXIT_INTERRUPTED:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(EXIT_INTERRUPTED)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
