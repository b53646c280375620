"""The ``vanav`` command line. It parses arguments and calls the library; nothing else.

Exit status: 0 success, 2 bad input (one line naming the file, row, column, topic or key),
1 internal failure.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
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
from vanav.evaluate import ALIGNMENTS, evaluate
from vanav.io import is_bag, write_stream
from vanav.io.atomic import atomic_write
from vanav.io.outputs import claim_bag, claim_dataset_dir, claim_file, claim_output_dir, record_outputs, written_by_vanav
from vanav.plots import mission_overview
from vanav.run import BACKENDS, check_backend_settings, run
from vanav.sim import get_scenario, list_scenarios, simulate
from vanav.streams import STREAMS
from vanav.measurements import check_imu_axes
from vanav.integrity import describe as integrity_settings
from vanav.suite import default_suite, describe_suite, load_suite, save_suite
from vanav.sweep import MissionSpec, montecarlo, tune
from vanav.trajectory import write_tum
from vanav.warm import PARTS as WARM_PARTS, check_parts, compile_kernels, is_compiled

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def _cmd_simulate(args) -> int:
    if args.list:
        rows = list_scenarios()
        width = max(len(name) for name, _ in rows)
        for name, desc in rows:
            print(f"{name:{width}s}  {desc}")
        return EXIT_OK
    if not args.scenario or not args.output:
        raise InputError("vanav simulate: give a SCENARIO and -o OUT (or --list)")
    if args.seed < 0:
        raise InputError(f"vanav simulate: --seed {args.seed}: a seed is a whole number >= 0")
    get_scenario(args.scenario)  # an unknown name first, before where it would be written
    if args.format == "dir":
        claim_dataset_dir(args.output, args.force)
    else:
        from vanav.io.bag import bag_path, write_bag  # rosbags loads only for bags

        target = claim_bag(bag_path(args.output, args.format), args.force)
        suite_path = claim_file(Path(str(target) + ".suite.toml"), args.force)
    t0, t1 = args.images_between if args.images_between else (0.0, None)
    if args.images_between and not (0.0 <= t0 < t1 and np.isfinite(t1)):
        raise InputError(f"vanav simulate: --images-between {t0:g} {t1:g}: give 0 <= T0 < T1 seconds")
    if args.plan is not None:
        _claim_plan_path(args, target=Path(args.output) if args.format == "dir" else target,
                         suite_path=None if args.format == "dir" else suite_path)
    ds = simulate(args.scenario, seed=args.seed)
    if args.images_between and t0 >= ds.duration:
        raise InputError(f"vanav simulate: --images-between {t0:g} {t1:g}: the mission ends at {ds.duration:g} s")
    if args.format == "dir":
        out = ds.save(args.output, overwrite=args.force)
    else:
        frames = None
        if args.images:
            from vanav.sim.render import mission_frames  # cv2 loads only for images

            frames = {c: mission_frames(args.scenario, ds.suite, t0, t1, seed=args.seed, progress=_progress(args), camera=c)
                      for c in range(len(ds.suite.cameras))}
        out = write_bag(ds, target, args.format, images=frames, overwrite=args.force)
        save_suite(ds.suite, suite_path)
        record_outputs(suite_path.parent, [suite_path.name])
        print(f"wrote {suite_path} (the simulated suite; pass it with --suite)")
    print(ds.summary())
    print(f"wrote {out}")
    if args.plan:
        from vanav.integrity import write_plan
        from vanav.sim import plan as scenario_plan

        try:
            write_plan(scenario_plan(args.scenario), args.plan)
        except OSError as e:
            raise InputError(f"{args.plan}: cannot write the plan ({e.strerror or e})") from None
        record_outputs(Path(args.plan).parent, [Path(args.plan).name])
        print(f"wrote {args.plan} (the manoeuvre as commanded: vanav run {out} --plan {args.plan} -o OUT)")
    if args.images and args.format == "dir":
        from vanav.sim.render import render_mission  # cv2 loads only for images

        for c, cam in enumerate(ds.suite.cameras):  # the first camera's in images/, the others' in images_NAME/
            folder = Path(args.output) / ("images" if c == 0 else f"images_{cam.name}")
            n = render_mission(args.scenario, ds.suite, folder, t0, t1, seed=args.seed, progress=_progress(args), camera=c)
            how = "" if c == 0 else f" --camera {cam.name}"
            print(f"wrote {n} camera frames and index.csv to {folder} (vanav detect {folder}{how} -o OUT)")
    elif args.images:
        names = ", ".join(ds.suite.camera_topics(c)[0] for c in range(max(1, len(ds.suite.cameras))))
        print(f"the camera frames are on {names} (sensor_msgs/Image, mono8) in {out}")
    return EXIT_OK


def _claim_plan_path(args, target: Path, suite_path: Path | None) -> None:
    """``simulate --plan``: a path the plan may be written to, checked before anything is
    simulated -- not the mission's own bag, suite or anything inside its dataset folder, not a
    folder, in a place that can hold a file, and (unless ``--force`` and vanav wrote it) new."""
    from vanav.io.outputs import check_parent

    if not args.plan:
        raise InputError("vanav simulate: --plan: an empty path")
    plan = Path(args.plan)
    mine = plan.resolve()
    out = target.resolve()
    if mine == out or out in mine.parents or (suite_path is not None and mine == suite_path.resolve()):
        raise InputError(f"{plan}: is the simulated mission's own output ({target}); give the plan a path of its own")
    if plan.is_dir():
        raise InputError(f"{plan}: is a folder; give the plan file's path")
    check_parent(plan)
    claim_file(plan, args.force)


def _cmd_detect(args) -> int:
    from vanav.vision.frontend import count_frames, detect_poses  # cv2 loads here

    claim_output_dir(args.output, DETECT_OUTPUTS)
    suite = resolve_suite(args.input, args.suite, what="camera and tag bundle")
    c, frames = _camera_frames(args, suite)
    corners: list = []
    table, counts = detect_poses(frames, suite, progress=_progress(args), total=count_frames(args.input), camera=c,
                                 corners=corners)
    if len(table) == 0:
        raise InputError(f"{args.input}: no frame gave a bundle pose ({counts}); nothing written")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    write_stream(out / "tag_pose.csv", table, STREAMS["tag_pose"])
    write_stream(out / "tag_detections.csv", corners[0], STREAMS["tag_detections"])
    record_outputs(out, DETECT_OUTPUTS)
    print(counts)
    print(f"wrote {out / 'tag_pose.csv'} ({len(table)} bundle poses with covariance) and {out / 'tag_detections.csv'} "
          f"({len(corners[0])} tags' corners)")
    return EXIT_OK


def _camera_frames(args, suite):
    """``(camera number, frames)`` of a detect-like command: ``--camera`` by name, ``--topic``."""
    from vanav.vision.frontend import image_source

    names = [c.name for c in suite.cameras]
    if args.camera is not None and args.camera not in names:
        raise InputError(f"vanav {args.command} --camera {args.camera}: the suite's cameras are {', '.join(names) or 'none'}")
    c = names.index(args.camera) if args.camera is not None else 0
    topic = args.topic or suite.camera_topics(c)[0]
    return c, image_source(args.input, topic, suite.dataset.t0_ns, suite.topics.imu)


def _cmd_calibrate_tags(args) -> int:
    from vanav.vision.calibrate import calibrate_bundle  # cv2, gtsam load here

    out = Path(args.output)
    if os.path.lexists(out) and not (out.is_file() and written_by_vanav(out.parent, out.name)):
        raise InputError(f"{out}: exists and is not a bundle file vanav wrote (choose another path)")
    if out.parent != Path("") and not out.parent.is_dir():
        raise InputError(f"{out}: cannot write there ({out.parent} is not a folder)")
    suite = resolve_suite(args.input, args.suite, what="camera and tag size")
    if suite.camera is None or suite.tags is None:
        raise InputError("vanav calibrate-tags: the suite needs [camera] (intrinsics) and [tags] (size_m)")
    c, frames = _camera_frames(args, suite)
    if args.reference is not None and args.reference < 0:
        raise InputError(f"vanav calibrate-tags --reference {args.reference}: a tag ID is >= 0")
    if _progress(args):
        frames = tqdm(frames, desc="frames", unit="frame")
    bundle, ids = None, None
    if suite.tags.bundle:  # several regions: one bundle at a time, its tags only
        names = [b.name for b in suite.tags.bundles]
        if args.bundle is None:
            raise InputError(f"vanav calibrate-tags: the suite has [[tags.bundle]] entries ({', '.join(names)}): "
                             "say which the frames are of with --bundle NAME")
        if args.bundle not in names:
            raise InputError(f"vanav calibrate-tags --bundle {args.bundle}: the suite's bundles are {', '.join(names)}")
        bundle = suite.tags.bundles[names.index(args.bundle)]
        ids = set(bundle.layout)
    elif args.bundle is not None:
        raise InputError(f"vanav calibrate-tags --bundle {args.bundle}: the suite has one bundle ([tags.layout]), "
                         "no [[tags.bundle]] entries")
    reference = args.reference
    if reference is None and bundle is not None:  # the tag at the bundle frame's origin, if one is
        at0 = [i for i, c in bundle.layout.items() if np.allclose(c, 0.0)]
        reference = at0[0] if at0 else None
    cal = calibrate_bundle(frames, suite.cameras[c], suite.tags.size_m, reference=reference, ids=ids)
    with atomic_write(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(cal.toml(suite.tags.size_m, suite.tags.family, bundle))
    record_outputs(out.parent, [out.name])
    for i in sorted(cal.tags):
        t = cal.tags[i]
        print(f"  tag {i:4d}: [{', '.join(f'{v:+.4f}' for v in t.centre)}] m, rpy [{', '.join(f'{v:+.3f}' for v in t.rpy_deg)}] deg"
              + ("  (reference)" if i == cal.reference else
                 f"  1-sigma {1e3 * max(t.sigma_pos_m):.2f} mm, {max(t.sigma_rot_deg):.3f} deg, {t.frames} frames"))
    if cal.not_connected:
        print(f"  not placed (never seen with a placed tag): {', '.join(map(str, cal.not_connected))}")
    if cal.unreadable or cal.stopped or cal.wrong_size:
        print(f"  skipped: {cal.unreadable} unreadable frame(s), {cal.wrong_size} of another size than the camera's"
              + (f"; the input ended early: {cal.stopped}" if cal.stopped else ""))
    if cal.inflation > 2.0:
        print(f"  {cal.viewpoints} viewpoints for {cal.frames_used} frames: the uncertainty is {math.sqrt(cal.inflation):.1f}x "
              "what the frames alone say (they repeat one view); move around the bundle for a better calibration")
    what = f"its [[tags.bundle]] {bundle.name!r} replaces the suite's" if bundle else "its [tags] layout replaces the suite's"
    print(f"wrote {out}: {len(cal.tags)} tags from {cal.frames_used} of {cal.frames_read} frames, corner RMS {cal.rms_px:.3f} px "
          f"({what})")
    return EXIT_OK


def _cmd_info(args) -> int:
    try:
        ds = load(args.input, suite=args.suite)
    except InputError:
        if is_bag(args.input) and Path(args.input).exists():  # what the bag holds helps to write [topics]
            from vanav.io.bagread import list_topics

            try:
                print(f"topics in {args.input} (type, messages):\n{list_topics(args.input).table()}")
            except Exception:
                pass
        raise
    check_backend_settings(ds.suite)
    print(ds.summary())
    if ds.recording is not None:
        print(f"topics in {ds.source} (type, messages, use; map others to streams in [topics]):")
        print(ds.recording.table())
        if ds.recording.imu_frame_id:
            print(f"IMU frame_id: {ds.recording.imu_frame_id!r}")
    check_imu_axes(ds)
    print(describe_suite(ds.suite, integrity_settings(ds.suite)))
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
    text = tr.stats.summary(tr.t, tr.mode)
    got = tr.trust()
    if got is not None and len(tr):
        trust, alert = got
        hpl = tr.hpl95
        ok = np.isfinite(hpl)
        if np.any(ok):
            share = float(np.mean(alert[ok]))
            fin = np.isfinite(trust)
            low = f"shortest trust_s {float(np.min(trust[fin])):.0f} s" if np.any(fin) else "trust_s beyond the horizon throughout"
            text += (f"\nintegrity (limit {tr.integrity[2]:g} m): hpl95_m median {np.median(hpl[ok]):.3f} m, max "
                     f"{np.max(hpl[ok]):.3f} m; alert {100 * share:.1f} % of the time; {low}")
    return text


#: what each command writes into its output folder (each replaced only when vanav wrote it)
RUN_OUTPUTS = ("trajectory.csv", "trajectory.tum", "truth.tum", "odometry", "odometry.bag", "odometry.mcap", "smoothed")
DETECT_OUTPUTS = ("tag_pose.csv", "tag_detections.csv")
EVAL_OUTPUTS = ("eval.md", "eval.csv", "eval.png")
COMPARE_OUTPUTS = ("comparison.md", "comparison.csv", "report.md", "report.html", "errors.png", "track.png", "dvl.png",
                   "overview.png",
                   *BACKENDS)
MONTECARLO_OUTPUTS = ("montecarlo.csv", "anees.png", "summary.md")
TUNE_OUTPUTS = ("tune.csv", "best.suite.toml", "summary.md")
DEMO_SCENARIOS = ("exp2", "exp2-dropout")
DEMO_OUTPUTS = ("report.md", *DEMO_SCENARIOS, *(f"{n}-overview.png" for n in DEMO_SCENARIOS))


def _bag_format_of(path: Path) -> tuple[str, str]:
    """The format of an input bag and the name of the Odometry bag written beside the run:
    ROS1 in, ROS1 out; MCAP in, MCAP out; ROS2 sqlite3 in, sqlite3 out."""
    if path.suffix.lower() == ".bag":
        return "bag1", "odometry.bag"
    if path.suffix.lower() == ".mcap":
        return "mcap", "odometry.mcap"
    if path.is_dir() and any(path.glob("*.mcap")):
        return "mcap", "odometry"
    return "bag2", "odometry"


def _cmd_run(args) -> int:
    from vanav.integrity import read_plan

    claim_output_dir(args.output, RUN_OUTPUTS)
    plan = read_plan(args.plan) if args.plan else None
    ds = load(args.input, suite=args.suite)
    print(f"running {args.backend} on {ds.name} ({ds.duration:.1f} s)", file=sys.stderr)
    tr = run(ds, backend=args.backend, progress=_progress(args))
    if plan is not None:
        t_first, t_last = (float(tr.t[0]), float(tr.t[-1])) if len(tr) else (0.0, 0.0)
        if plan.t[-1] < t_first or plan.t[0] > t_last:
            hint = " (nanoseconds? its t is seconds on the dataset's clock)" if abs(plan.t[0]) > 1e9 else ""
            print(f"warning: {args.plan}: the plan ({plan.t[0]:g} to {plan.t[-1]:g} s) lies outside the mission "
                  f"({t_first:g} to {t_last:g} s): its end rows hold{hint}", file=sys.stderr)
        for t in (tr, *tr.variants.values()):
            t.predict_integrity(*t.integrity_model, plan=plan)
    out = Path(args.output)
    # everything else first, trajectory.csv (the file readers open) last: an interrupt leaves no
    # folder that looks complete
    for name, variant in tr.variants.items():  # e.g. the fixed-lag smoother's smoothed trajectory
        variant.save(out / name)
        print(f"wrote {out / name / 'trajectory.csv'} ({variant.backend})")
    if args.frames != "ned" and not is_bag(args.input):
        print(f"warning: --frames {args.frames}: applies to the Odometry bag written for a bag input; "
              f"{args.input} is a dataset directory", file=sys.stderr)
    if is_bag(args.input):
        from vanav.io.bagwrite import ODOMETRY_FRAMES, body_rates, write_odometry  # rosbags loads only for bags

        fmt, name = _bag_format_of(Path(args.input))
        odo = write_odometry({args.backend: tr}, out / name, fmt, frames=args.frames,
                             rates={args.backend: body_rates(ds, tr)}, overwrite=True)
        print(f"wrote {odo} (nav_msgs/Odometry on /vanav/{args.backend.replace('-', '_')}/odometry and /tf, "
              f"frames {' / '.join(ODOMETRY_FRAMES[args.frames])})")
    if ds.truth is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_tum(out / "truth.tum", ds.truth.t, ds.truth[["n", "e", "d"]], ds.truth[["qw", "qx", "qy", "qz"]], ds.t0_ns)
    csv, tum = tr.save(out)
    record_outputs(out, RUN_OUTPUTS)
    print(_run_summary(tr))
    if plan is not None:
        print(f"trust_s predicted along the plan {args.plan} ({len(plan.t)} rows, {plan.t[0]:g} to {plan.t[-1]:g} s)")
    if ds.truth is not None:
        reference = "the RTK INS" if ds.truth is ds.rtk else "truth"
        print(f"against {reference}:")
        print(evaluate(tr, ds.truth))
    print(f"wrote {csv} and {tum}")
    return EXIT_OK


def _cmd_eval(args) -> int:
    from vanav.references import as_reference, as_trajectory, load_source, on_clock, shifted

    if not (args.max_diff > 0 and np.isfinite(args.max_diff)):
        raise InputError(f"--max-diff {args.max_diff:g}: must be > 0 seconds")
    if not (args.rpe_delta > 0 and np.isfinite(args.rpe_delta)):
        raise InputError(f"--rpe-delta {args.rpe_delta:g}: must be > 0 metres")
    out = claim_output_dir(args.output, EVAL_OUTPUTS) if args.output else None
    suite = load_suite(args.suite) if args.suite else None
    est, t0_est, est_name = load_source(args.trajectory, args.frames, suite)
    est = as_trajectory(est, est_name)
    ref, t0_ref, ref_name = load_source(args.reference, args.frames, suite)
    ref = on_clock(as_reference(ref), t0_ref, t0_est)
    if est.t.size and est.t[0] > 1e6:  # epoch seconds: report and plot from the estimate's start
        shift = float(np.floor(est.t[0]))
        est = dataclasses.replace(est, t=est.t - shift)
        ref = shifted(ref, -shift)
    rep = evaluate(est, ref, align=args.align, max_diff=args.max_diff, rpe_delta_m=args.rpe_delta,
                   reference_cov=not args.exact_reference)
    if "(TUM)" in est_name or "(TUM)" in ref_name:
        rep.metrics["velocity_from"] = "differences"
    if len(rep.t) < 10:
        print(f"warning: only {len(rep.t)} associated samples: the statistics say little", file=sys.stderr)
    print(f"{est_name} against {ref_name} ({len(rep.t)} associated samples within {args.max_diff:g} s):")
    print(rep)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        from vanav.plots import error_figure

        fig = error_figure({"estimate": (est, rep)}, out / "eval.png", title=f"{Path(est_name.split(' ')[0]).name} "
                           f"against {Path(ref_name.split(' ')[0]).name}")
        with atomic_write(out / "eval.csv", "w", encoding="utf-8", newline="\n") as fh:
            fh.write("t,e_p,e_psi_deg,e_v,nees\n")
            for row in zip(rep.t, rep.e_p, np.degrees(rep.e_psi), rep.e_v, rep.nees):
                fh.write(",".join(repr(float(v)) for v in row) + "\n")
        with atomic_write(out / "eval.md", "w", encoding="utf-8") as fh:
            fh.write(f"# {est_name} against {ref_name}\n\n```\n{rep}\n```\n\n| metric | value |\n|---|---|\n")
            fh.writelines(f"| {k} | {v} |\n" for k, v in rep.metrics.items())
            fh.write(f"\n![errors]({fig.name})\n")
        record_outputs(out, EVAL_OUTPUTS)
        print(f"wrote {out / 'eval.md'}, eval.csv and {fig.name}")
    return EXIT_OK


def _cmd_suite_import(args) -> int:
    from vanav.kalibr import import_kalibr

    target = claim_file(args.output, args.force, replaces="a suite vanav wrote")
    base = load_suite(args.base) if args.base else default_suite()
    suite, notes = import_kalibr(base, args.kalibr_imu, args.kalibr_camchain, args.camera)
    for n in notes:
        print(n)
    target.parent.mkdir(parents=True, exist_ok=True)
    save_suite(suite, target)
    record_outputs(target.parent, [target.name])
    print(f"wrote {target} (check it with: vanav suite show {target})")
    return EXIT_OK


def _cmd_live(args) -> int:
    from vanav.live.app import LiveOptions, parse_source, run_live  # pymavlink loads only for live

    if args.speed is not None and not (0.01 <= args.speed <= 1000.0):
        raise InputError(f"--speed {args.speed:g}: must be a number from 0.01 to 1000 (times real time)")
    if args.duration is not None and not 0 < args.duration <= 1e7:
        raise InputError(f"--duration {args.duration:g}: must be > 0 seconds (and finite)")
    replay = None
    if args.replay:
        if not os.path.exists(args.replay) and args.replay in dict(list_scenarios()):
            replay = simulate(args.replay, seed=0)  # a scenario's mission, simulated here
        else:
            replay = load(args.replay, suite=args.suite)
        suite = replay.suite
    else:
        if not args.suite:
            raise InputError("vanav live: give --suite SUITE.toml (the vessel's sensors), or --replay DATASET_OR_BAG")
        if not args.imu:
            raise InputError("vanav live: give --imu mavlink:udpin:HOST:PORT")
        parse_source(args.imu, "imu")
        if args.dvl:
            parse_source(args.dvl, "dvl")
        suite = load_suite(args.suite)
    if args.record:
        from vanav.io.outputs import claim_bag

        if not str(args.record).endswith(".mcap"):
            raise InputError(f"--record {args.record}: the recording is an MCAP file (name it *.mcap)")
        if os.path.lexists(args.record) or os.path.lexists(str(args.record) + ".part"):
            raise InputError(f"--record {args.record}: exists (or its .part); give another name (vanav live never "
                             "replaces a recording)")
        claim_bag(args.record)
    backends = tuple(b.strip() for b in args.backends.split(","))
    if backends not in (("mekf",), ("mekf", "fixed-lag")):
        raise InputError(f"--backends {args.backends}: give mekf (the navigation output) or mekf,fixed-lag (the "
                         "fixed-lag smoother alongside as the comparator)")
    opts = LiveOptions(suite=suite, imu=args.imu, dvl=args.dvl, record=args.record, mavlink_out=args.mavlink_out,
                       duration=args.duration, replay=replay, speed=args.speed or 1.0, status=not args.quiet,
                       foxglove=None if args.foxglove == "off" else args.foxglove, camera=args.camera,
                       backends=backends)
    if args.camera and not replay:
        from vanav.live.camera import check_source

        check_source(args.camera)
    rt = run_live(opts)
    if rt.rt is None and rt.n_final == 0:
        why = ("no IMU sample arrived" if rt.t0_us is None else
               "no [initial_state] and no accepted tag pose")
        print(f"vanav live: the filter did not start ({why})", file=sys.stderr)
    return EXIT_OK


def _cmd_suite_show(args) -> int:
    the_suite = load_suite(args.suite_file)
    print(describe_suite(the_suite, integrity_settings(the_suite)))
    return EXIT_OK


def _backends(text: str) -> tuple:
    names = tuple(b.strip() for b in text.split(",") if b.strip())
    bad = [b for b in names if b not in BACKENDS]
    if bad or not names:
        raise InputError(f"--backends: unknown backend(s) {', '.join(bad) or '(none)'} (available: {', '.join(BACKENDS)})")
    return names


def _cmd_compare(args) -> int:
    claim_output_dir(args.output, COMPARE_OUTPUTS)
    backends = _backends(args.backends)
    ds = load(args.input, suite=args.suite)
    reference, ref_name = None, ""
    if args.reference:
        from vanav.references import as_reference, load_source, on_clock

        ref, t0_ref, ref_name = load_source(args.reference, args.frames, ds.suite)
        reference = on_clock(as_reference(ref), t0_ref, ds.t0_ns or None)
    print(f"comparing {', '.join(backends)} on {ds.name} ({ds.duration:.1f} s)", file=sys.stderr)
    cmp = compare(ds, backends, progress=_progress(args), reference=reference, reference_name=ref_name)
    print(cmp)
    report = cmp.write(args.output)
    record_outputs(args.output, COMPARE_OUTPUTS)
    print(f"wrote {report} (and report.html), comparison.md, comparison.csv, the figures and each backend's trajectory")
    return EXIT_OK


def _cmd_sweep_montecarlo(args) -> int:
    claim_output_dir(args.output, MONTECARLO_OUTPUTS)
    res = montecarlo(args.scenario, args.runs, _backends(args.backends), args.first_seed, args.t_end,
                     "serial" if args.serial else args.scheduler, args.workers, progress=_progress(args))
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
               scheduler="serial" if args.serial else args.scheduler, workers=args.workers, progress=_progress(args))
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
    with tqdm(total=1 + 2 * len(scenarios), desc="demo", unit="step", disable=not _progress(args)) as bar:
        # compile (or load from the cache) the compiled cores first, so the speed columns are the backends'
        if not is_compiled():
            print("vanav: compiling the numba kernels first (once per install, about a minute and a half; "
                  "'vanav compile' does it ahead)", file=sys.stderr, flush=True)
        compile_kernels(("mekf", "graph"))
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


def _cmd_compile(args) -> int:
    parts = tuple(p.strip() for p in args.parts.split(",") if p.strip())
    if args.jobs < 1:
        raise InputError(f"--jobs: {args.jobs} is not a number of processes (1 or more)")
    try:
        check_parts(parts)
    except ValueError as exc:
        raise InputError(f"--parts: {exc}") from None
    total = compile_kernels(parts, jobs=args.jobs, on_done=lambda p, s: print(f"{p:<10} {s:6.1f} s", flush=True))
    print(f"{len(total)} part(s) ready in numba's cache (compiled where they were not; later runs only load them)")
    return EXIT_OK


class _Parser(argparse.ArgumentParser):
    """argparse with vanav's rule for bad input: one line naming it and exit status 2 (argparse
    itself prints its usage block first and a line of its own)."""

    def error(self, message):
        raise InputError(f"{message} (see {self.prog} --help)")


class _Help(argparse.HelpFormatter):
    """Help that shows every option's default (where it has one that a flag does not say itself)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def _progress(args) -> bool:
    """The one rule for progress bars: on a terminal, unless ``-q``; in a pipe only with ``--progress``."""
    if getattr(args, "quiet", False):
        return False
    return bool(getattr(args, "progress", False)) or sys.stderr.isatty()


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the traceback of internal errors")
    long_run = argparse.ArgumentParser(add_help=False)
    long_run.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    long_run.add_argument("--progress", action="store_true",
                          help="a progress bar even when stderr is not a terminal (default: only on a terminal)")
    suite_opt = argparse.ArgumentParser(add_help=False)
    suite_opt.add_argument("--suite", default=None,
                           help="suite.toml to use instead of the input's own (default: suite.toml in a dataset, "
                                "INPUT.suite.toml beside a bag, else the paper's suite with a warning)")

    p = _Parser(prog="vanav", description="Visual-acoustic navigation for small USVs in harbors: an "
                                "INS aided by a DVL and AprilTag bundle poses (MEKF in real time, GTSAM smoothers)",
                                formatter_class=_Help)
    p.add_argument("--version", action="version", version=f"vanav {_version()}")
    p.add_argument("--debug", action="store_true", help="show the traceback of internal errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name, helptext, *parents):
        return sub.add_parser(name, help=helptext, description=helptext, parents=[common, *parents], formatter_class=_Help)

    d = command("demo", "simulate the paper's harbor experiment, run every backend, write a report", long_run)
    d.add_argument("-o", "--output", default="vanav-demo", help="output folder")
    d.add_argument("--seed", type=int, default=0, help="seed of the simulated missions")
    d.set_defaults(func=_cmd_demo)

    s = command("simulate", "write a simulated mission (dataset directory or bag)", long_run)
    s.add_argument("scenario", nargs="?", help="scenario name (see --list)")
    s.add_argument("-o", "--output", help="output dataset directory or bag")
    s.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and events")
    s.add_argument("--format", choices=["dir", "bag1", "bag2", "mcap"], default="dir",
                   help="dataset directory, ROS1 bag, ROS2 sqlite3 bag or ROS2 MCAP (-o m.mcap: the file itself)")
    s.add_argument("--list", action="store_true", help="list the scenarios")
    s.add_argument("--force", action="store_true",
                   help="replace OUT if it is a vanav dataset or bag (never anything else)")
    s.add_argument("--images", action="store_true", help="also render the left camera's frames (OUT/images)")
    s.add_argument("--images-between", nargs=2, type=float, metavar=("T0", "T1"),
                   help="render only the frames between T0 and T1 seconds (default: all)")
    s.add_argument("--plan", metavar="CSV", help="also write the manoeuvre as commanded (surge and heading, without "
                   "the waves) as a plan for vanav run --plan")
    s.set_defaults(func=_cmd_simulate)

    dt = command("detect", "camera images (folder or bag topic) -> tag_pose.csv with covariance, tag_detections.csv",
                 long_run, suite_opt)
    dt.add_argument("input", help="image folder (index.csv or times in the file names) or ROS bag")
    dt.add_argument("-o", "--output", required=True, help="output folder for tag_pose.csv and tag_detections.csv")
    dt.add_argument("--topic", help="image topic in a bag (default: [topics] images, or the camera's)")
    dt.add_argument("--camera", help="which [[camera]] took the images, by name (default: the first)")
    dt.set_defaults(func=_cmd_detect)

    ct = command("calibrate-tags", "frames that see several tags -> each tag's pose in the bundle ([tags.layout])",
                 long_run, suite_opt)
    ct.add_argument("input", help="image folder (index.csv or times in the file names) or ROS bag")
    ct.add_argument("-o", "--output", required=True, help="the bundle file to write (TOML, [tags] with its layout)")
    ct.add_argument("--topic", help="image topic in a bag (default: [topics] images, or the camera's)")
    ct.add_argument("--camera", help="which [[camera]] took the images, by name (default: the first)")
    ct.add_argument("--reference", type=int, help="the tag whose frame is the bundle's (default: the one at the "
                    "bundle's origin, else the one seen most)")
    ct.add_argument("--bundle", help="with [[tags.bundle]] entries: which bundle the frames are of, by name")
    ct.set_defaults(func=_cmd_calibrate_tags)

    r = command("run", "estimate a mission with one backend; writes trajectory.csv and trajectory.tum", long_run, suite_opt)
    r.add_argument("input", help="dataset directory or ROS bag (.bag, ROS2 folder, .mcap)")
    r.add_argument("--backend", default="mekf", choices=list(BACKENDS),
                   help="mekf: the real-time filter; fixed-lag: iSAM2 fixed-lag smoother (online and smoothed); "
                        "batch: full-batch smoother (post-mission)")
    r.add_argument("-o", "--output", required=True, help="output folder")
    r.add_argument("--frames", choices=["ned", "ros"], default="ned",
                   help="axes of the Odometry bag written for a bag input: ned (ned / base_link_frd) or ros "
                        "(REP-105 map ENU / REP-103 base_link FLU)")
    r.add_argument("--plan", metavar="CSV", help="the planned motion (t,vn,ve[,yaw] on the mission's clock): trust_s "
                   "predicted along it instead of at the present velocity")
    r.set_defaults(func=_cmd_run)

    c = command("compare", "one mission through several backends: table, figures and a report", long_run, suite_opt)
    c.add_argument("input", help="dataset directory or ROS bag")
    c.add_argument("-o", "--output", required=True, help="output folder")
    c.add_argument("--backends", default=",".join(BACKENDS), help="comma-separated backends")
    c.add_argument("--reference", help="the reference to compare against, as vanav eval reads it (default: the "
                                       "input's truth.csv or RTK INS)")
    c.add_argument("--frames", choices=["auto", "ned", "enu"], default="auto", help="axes of a bag or TUM reference")
    c.set_defaults(func=_cmd_compare)

    w = command("sweep", "Monte Carlo and tuning sweeps on Dask (a local cluster by default)")
    wsub = w.add_subparsers(dest="sweep", required=True, metavar="SWEEP")
    for name, helptext in (("montecarlo", "N seeds of a scenario through each backend: ANEES with its band, RMSE spread"),
                           ("tune", "the paper's tuning: a search over the diagonal of Rd (and Qd), best suite written")):
        q = wsub.add_parser(name, help=helptext, description=helptext, parents=[common, long_run], formatter_class=_Help)
        if name == "montecarlo":
            q.add_argument("scenario", help="scenario name (vanav simulate --list)")
            q.add_argument("--runs", type=int, default=10, help="number of seeds")
            q.add_argument("--backends", default=",".join(BACKENDS), help="comma-separated backends")
            q.set_defaults(func=_cmd_sweep_montecarlo)
        else:
            q.add_argument("input", help="dataset directory or bag, or a scenario name (exp2, exp2:3 for one seed)")
            q.add_argument("--seeds", type=int, default=2, help="seeds of a scenario to tune on")
            q.add_argument("--check", nargs="*", help="missions for the consistency check (default: the next 3 seeds)")
            q.add_argument("--params", default="dvl,tag_pos,tag_yaw",
                           help="dvl, tag_pos, tag_yaw (Rd), accel_noise, gyro_noise (Qd); comma-separated")
            q.add_argument("--rounds", type=int, default=2, help="rounds of the coordinate search")
            q.add_argument("--backend", default="mekf", choices=list(BACKENDS), help="the backend tuned")
            q.add_argument("--suite", help="suite.toml to use instead of the datasets' (default: each dataset's own)")
            q.set_defaults(func=_cmd_sweep_tune)
        q.add_argument("-o", "--output", required=True, help="output folder")
        q.add_argument("--first-seed", type=int, default=0, help="the first seed")
        q.add_argument("--t-end", type=float, default=None, help="cut each mission at this time [s] (default: whole)")
        q.add_argument("--scheduler", help="address of an existing Dask scheduler (default: a local cluster)")
        q.add_argument("--workers", type=int, default=None, help="local cluster workers (default: one per core)")
        q.add_argument("--serial", action="store_true", help="run in this process, without Dask")

    e = command("eval", "the metrics of one estimate against a reference: e_p, e_psi, APE, RPE, drift, NEES")
    e.add_argument("trajectory", help="the estimate: trajectory.csv (or its folder), a TUM file, or BAG:/TOPIC "
                                      "(Odometry or pose)")
    e.add_argument("reference", help="the reference: truth.csv or a dataset directory, trajectory.csv, a TUM file, or "
                                     "BAG:/TOPIC (Odometry, pose or NavSatFix)")
    e.add_argument("--align", choices=list(ALIGNMENTS), default="none",
                   help="align the estimate to the reference first: yaw (translation + heading) or se3 (Umeyama)")
    e.add_argument("--max-diff", type=float, default=0.01, help="largest time difference of an associated pair [s]")
    e.add_argument("--rpe-delta", type=float, default=10.0, help="distance of the relative pose error [m]")
    e.add_argument("--frames", choices=["auto", "ned", "enu"], default="auto",
                   help="axes of bag and TUM poses: auto (bags by frame name, REP-103/105 otherwise; TUM as NED, "
                        "as vanav writes it), ned or enu")
    e.add_argument("--exact-reference", action="store_true",
                   help="take the reference as exact: leave its reported covariance (an RTK INS's accuracies, an "
                        "Odometry's pose covariance) out of the NEES")
    e.add_argument("--suite", help="suite.toml with [site] origin_* (for a NavSatFix reference)")
    e.add_argument("-o", "--output", help="folder for eval.md, eval.csv and eval.png (default: print only)")
    e.set_defaults(func=_cmd_eval)

    lv = command("live", "the navigation system on the vehicle: the sensors' protocols in, ODOMETRY out, a recording",
                 suite_opt)
    lv.add_argument("--imu", help="the IMU: mavlink:udpin:HOST:PORT (HIGHRES_IMU, SCALED_IMU or RAW_IMU)")
    lv.add_argument("--dvl", help="the DVL: a50:HOST[:PORT] (Water Linked A50 TCP JSON, port 16171 by default)")
    lv.add_argument("--camera", help="the camera: an OpenCV VideoCapture source (device index, file, RTSP URL, "
                                     "GStreamer pipeline) or a folder frames are written into")
    lv.add_argument("--record", help="record every input and the estimate to this MCAP file (vanav run replays it)")
    lv.add_argument("--mavlink-out", help="send ODOMETRY to udpout:HOST:PORT (the autopilot's external navigation)")
    lv.add_argument("--foxglove", default="127.0.0.1:8765", help="HOST:PORT of the Foxglove live view ('off': none)")
    lv.add_argument("--backends", default="mekf", help="mekf, or mekf,fixed-lag: the fixed-lag smoother alongside "
                                                       "in its own process, recorded and shown beside the MEKF")
    lv.add_argument("--duration", type=float, help="stop after this many seconds (default: at SIGINT / SIGTERM)")
    lv.add_argument("--replay", help="play this dataset, bag or scenario (vanav simulate --list) through simulated "
                                     "devices on 127.0.0.1 instead of sensors")
    lv.add_argument("--speed", type=float, default=None, help="replay speed (default: 1, real time)")
    lv.add_argument("-q", "--quiet", action="store_true", help="no status line")
    lv.set_defaults(func=_cmd_live)

    i = command("info", "validate an input and summarise it: streams, bag topics, the effective suite", suite_opt)
    i.add_argument("input", help="dataset directory or ROS bag")
    i.set_defaults(func=_cmd_info)

    cp = command("compile", "compile the numba kernels into their cache now (once per install), so that the first "
                 "mission starts at full speed")
    cp.add_argument("--parts", default=",".join(WARM_PARTS),
                    help="which kernels, comma-separated")
    cp.add_argument("-j", "--jobs", type=int, default=min(2, os.cpu_count() or 1),
                    help="processes compiling at once")
    cp.set_defaults(func=_cmd_compile)

    st = command("suite", "suite files: import Kalibr calibrations, show the effective suite")
    ssub = st.add_subparsers(dest="suite_command", required=True, metavar="ACTION")
    si = ssub.add_parser("import", help="Kalibr imu.yaml and camchain.yaml into a suite.toml", parents=[common],
                         formatter_class=_Help, description="Kalibr imu.yaml and camchain.yaml into a suite.toml")
    si.add_argument("--kalibr-imu", help="Kalibr imu.yaml (noise densities, random walks, update rate)")
    si.add_argument("--kalibr-camchain", help="Kalibr camchain.yaml or camchain-imucam.yaml")
    si.add_argument("--camera", default="cam0", help="the camera of the chain to import")
    si.add_argument("--base", help="suite.toml to start from (default: the paper's suite)")
    si.add_argument("-o", "--output", required=True, help="the suite.toml to write")
    si.add_argument("--force", action="store_true", help="replace OUTPUT if vanav wrote it")
    si.set_defaults(func=_cmd_suite_import)
    ss = ssub.add_parser("show", help="every value of a suite with its source (file or default)", parents=[common],
                         formatter_class=_Help, description="every value of a suite with its source (file or default)")
    ss.add_argument("suite_file", help="suite.toml")
    ss.set_defaults(func=_cmd_suite_show)
    return p


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("vanav")
    except Exception:  # running from a checkout that is not installed
        from vanav import __version__

        return __version__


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
    except BrokenPipeError:  # the reader of our output went away (| head): nothing more to say
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        return EXIT_OK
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
