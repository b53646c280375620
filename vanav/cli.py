"""The ``vanav`` command line. It parses arguments and calls the library; nothing else.

Exit status: 0 success, 2 bad input (one line naming the file, row, column, topic or key),
1 internal failure.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from vanav.errors import DataWarning, InputError

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT = 0, 1, 2


def _cmd_simulate(args) -> int:
    from vanav.sim import list_scenarios, simulate

    if args.list:
        for name, desc in list_scenarios():
            print(f"{name:14s} {desc}")
        return EXIT_OK
    if not args.scenario or not args.output:
        raise InputError("vanav simulate: give a SCENARIO and -o OUT (or --list)")
    ds = simulate(args.scenario, seed=args.seed)
    out = ds.save(args.output)
    print(ds.summary())
    print(f"wrote {out}")
    return EXIT_OK


def _cmd_info(args) -> int:
    from vanav.dataset import load

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DataWarning)
        ds = load(args.input, suite=args.suite)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    print(ds.summary())
    return EXIT_OK


def _cmd_demo(args) -> int:
    from tqdm import tqdm

    from vanav.plots import mission_overview
    from vanav.sim import simulate

    out = Path(args.output)
    scenarios = ["exp2", "exp2-dropout"]
    lines = ["# vanav demo: the paper's experiment 2, simulated", ""]
    for name in tqdm(scenarios, desc="simulating", unit="mission", disable=args.quiet):
        ds = simulate(name, seed=args.seed)
        ds.save(out / name)
        fig = mission_overview(ds, out / f"{name}-overview.png")
        summary = ds.summary()
        print(summary)
        lines += [f"## {name}", "", ds.suite.dataset.description, "", "```", summary, "```", "", f"![{name}]({fig.name})", ""]
    lines += ["The estimators (MEKF, fixed-lag and batch smoothers) are not part of this release yet;",
              "the datasets above are what they will read (`vanav.load(DIR)`).", ""]
    from vanav.io.atomic import atomic_write

    with atomic_write(out / "report.md", "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines))
    print(f"wrote {out / 'report.md'} with figures and the simulated datasets")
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
    s.add_argument("--format", choices=["dir"], default="dir", help="output format (dataset directory)")
    s.add_argument("--list", action="store_true", help="list the scenarios")
    s.set_defaults(func=_cmd_simulate)

    i = sub.add_parser("info", help="validate a dataset directory and summarise it")
    i.add_argument("input")
    i.add_argument("--suite", help="suite.toml to use instead of the dataset's")
    i.set_defaults(func=_cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except InputError as exc:
        print(f"vanav: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("vanav: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # an internal failure: one line, the traceback on request
        if args.debug:
            raise
        print(f"vanav: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
