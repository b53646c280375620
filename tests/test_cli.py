"""The vanav command line: what users type, with its exit status and output."""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time

import pytest

import vanav
from vanav.cli import main


def test_simulate_list_names_every_scenario(capsys):
    assert main(["simulate", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("exp1-s1", "exp1-s2", "exp1-s3", "exp2", "exp2-dropout"):
        assert name in out


@pytest.mark.slow
def test_simulate_writes_a_loadable_dataset(tmp_path, capsys):
    assert main(["simulate", "exp1-s2", "-o", str(tmp_path / "s2"), "--seed", "3"]) == 0
    ds = vanav.load(tmp_path / "s2")
    assert ds.suite.dataset.seed == 3 and ds.suite.dataset.scenario == "exp1-s2"
    assert ds.equals(vanav.simulate("exp1-s2", seed=3))
    assert "wrote" in capsys.readouterr().out


def test_unknown_scenario_exits_2_with_one_line(tmp_path, capsys):
    assert main(["simulate", "exp9", "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["vanav: error: unknown scenario 'exp9'; known: exp1-s1, exp1-s2, exp1-s3, exp2, exp2-dropout, exp1-partial-lock, exp1-shoal, harbor-tour, station-2h"]
    assert not (tmp_path / "x").exists()


def test_info_on_missing_input_exits_2(capsys):
    assert main(["info", "/no/such/dir"]) == 2
    assert "no such file or directory" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_writes_report_figures_and_datasets(tmp_path):
    # through the installed console script, as a user runs it
    r = subprocess.run([sys.executable, "-m", "vanav.cli", "demo", "-q", "-o", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    i = lines.index(next(ln for ln in lines if ln.startswith("exp2: ")))
    rmse = {ln.split()[0]: float(ln.split()[1].rstrip("m")) for ln in lines[i + 2:i + 5]}
    assert set(rmse) == {"mekf", "fixed-lag", "batch"}
    assert 0.0 < rmse["batch"] < rmse["mekf"] < 0.2  # the table is the measured accuracy, not a placeholder
    rows = list(csv.DictReader(open(tmp_path / "exp2" / "comparison" / "comparison.csv")))
    assert {r["backend"]: float(r["pos_rmse_m"]) for r in rows} == pytest.approx(rmse, abs=6e-4)
    for f in ("report.md", "exp2-overview.png", "exp2/comparison/errors.png", "exp2-dropout/comparison/errors.png",
              "exp2/comparison/track.png", "exp2/comparison/dvl.png", "exp2/comparison/report.html", "exp2/imu.csv",
              "exp2-dropout/tag_pose.csv", "exp2/comparison/mekf/trajectory.csv", "exp2/comparison/batch/trajectory.tum",
              "exp2/comparison/fixed-lag/smoothed/trajectory.csv"):
        assert (tmp_path / f).stat().st_size > 1000, f
    assert (tmp_path / "exp2-overview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (tmp_path / "report.md").read_text()
    assert "exp2/comparison/errors.png" in report and "| batch |" in report


@pytest.mark.slow
def test_run_and_eval_from_the_command_line(tmp_path, capsys):
    ds = vanav.simulate("exp2", seed=5).between(30.0, 60.0)
    ds.save(tmp_path / "m")
    assert main(["run", str(tmp_path / "m"), "--backend", "mekf", "-o", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "tags     " in out and "rejected: too_few_tags" in out and "horizontal position: RMSE" in out
    tr = vanav.load_trajectory(tmp_path / "out")
    assert len(tr) == len(ds.imu)
    assert main(["eval", str(tmp_path / "out" / "trajectory.csv"), str(tmp_path / "m")]) == 0
    rmse = float(capsys.readouterr().out.split("RMSE ")[1].split(" m")[0])
    assert rmse == pytest.approx(vanav.evaluate(tr, ds.truth).metrics["pos_rmse_m"], abs=1e-3)


def test_run_on_bad_input_exits_2(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nothing"), "-o", str(tmp_path / "o")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def _actions(parser, path=()):
    """Every (command path, action) of the parser and its subcommands."""
    import argparse

    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _actions(sub, path + (name,))
        else:
            yield path, a


def test_every_option_has_help_and_its_default_shows(capsys):
    import argparse

    from vanav.cli import build_parser

    seen = 0
    for path, a in _actions(build_parser()):
        if isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
            continue
        assert a.help, f"vanav {' '.join(path)} {a.option_strings or a.dest}: no help text"
        seen += 1
    assert seen > 60
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert "mekf: the real-time filter" in out and "(default: mekf)" in out and "(default: ned)" in out
    with pytest.raises(SystemExit):
        main(["sweep", "tune", "--help"])
    assert "(default: dvl,tag_pos,tag_yaw)" in capsys.readouterr().out


def test_version_and_debug_anywhere(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"vanav {vanav.__version__}"
    for argv in (["--debug", "info", str(tmp_path / "none")], ["info", str(tmp_path / "none"), "--debug"]):
        assert main(argv) == 2  # bad input stays one line, --debug or not
        assert "no such file or directory" in capsys.readouterr().err


@pytest.mark.parametrize("sig,after_s", [(signal.SIGINT, 0.25), (signal.SIGTERM, 0.25), (signal.SIGINT, 0.8),
                                         (signal.SIGTERM, 0.8)])
def test_a_signal_while_the_command_loads_ends_in_one_line(tmp_path, sig, after_s):
    """The handlers are in place before numpy, GTSAM and numba load (``import vanav`` loads
    nothing): an interrupt in the first second is the same one line and exit 130 as later."""
    proc = subprocess.Popen([sys.executable, "-m", "vanav", "demo", "-q", "-o", str(tmp_path / "d")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(after_s)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err == "vanav: interrupted\n", err


def test_an_interrupt_python_would_swallow_still_ends_the_run(tmp_path):
    """A Ctrl-C that lands in a destructor or in the import machinery's weak-reference callback is
    only printed as "Exception ignored" by Python, and the run went on (a demo interrupted 0.8 s
    after its start, while it loaded, ran to its end): vanav ends it as any interrupt."""
    code = ("import time, vanav._entry as e\ne.install()\nclass X:\n    def __del__(self):\n        raise KeyboardInterrupt\n"
            "x = X()\ndel x\ntime.sleep(30)\nprint('went on')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=25)
    assert proc.returncode == 130 and proc.stderr == "vanav: interrupted\n" and proc.stdout == "", proc


def test_compile_builds_the_kernels_of_the_parts_asked_and_names_a_bad_part(capsys):
    from vanav.filters import _core as core
    from vanav.live import mav

    assert main(["compile", "--parts", "streaming,live", "-j", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in out[:2]] == ["streaming", "live"] and out[2].startswith("2 part(s) ready")
    # compiled (or loaded) for the argument types the backends pass: one signature each
    assert len(core.step_core.signatures) == 1
    assert len(mav.odometry_frame.signatures) == 1
    from vanav.warm import is_compiled

    assert is_compiled()  # the demo's "compiling first" notice stays off
    cache_file = core.replay_core._cache._cache_file
    real = cache_file._index_path
    try:
        cache_file._index_path = real + ".absent"
        assert not is_compiled()  # a fresh install: the demo says why its first step is long
    finally:
        cache_file._index_path = real
    for bad in (["--parts", "mekf,gpu"], ["--parts", ","], ["-j", "0"], ["-j", "x"], ["--bogus"]):
        assert main(["compile", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("vanav: error: "), err
        assert any(k in err[0] for k in ("'gpu'", "--parts", "--jobs", "-j/--jobs", "--bogus")), err
