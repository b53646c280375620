"""The vanav command line: what users type, with its exit status and output."""

from __future__ import annotations

import subprocess
import sys

import vanav
from vanav.cli import main


def test_simulate_list_names_every_scenario(capsys):
    assert main(["simulate", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("exp1-s1", "exp1-s2", "exp1-s3", "exp2", "exp2-dropout"):
        assert name in out


def test_simulate_writes_a_loadable_dataset(tmp_path, capsys):
    assert main(["simulate", "exp1-s2", "-o", str(tmp_path / "s2"), "--seed", "3"]) == 0
    ds = vanav.load(tmp_path / "s2")
    assert ds.suite.dataset.seed == 3 and ds.suite.dataset.scenario == "exp1-s2"
    assert ds.equals(vanav.simulate("exp1-s2", seed=3))
    assert "wrote" in capsys.readouterr().out


def test_unknown_scenario_exits_2_with_one_line(tmp_path, capsys):
    assert main(["simulate", "exp9", "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["vanav: error: unknown scenario 'exp9'; known: exp1-s1, exp1-s2, exp1-s3, exp2, exp2-dropout"]
    assert not (tmp_path / "x").exists()


def test_info_on_missing_input_exits_2(capsys):
    assert main(["info", "/no/such/dir"]) == 2
    assert "no such file or directory" in capsys.readouterr().err


def test_demo_writes_report_figures_and_datasets(tmp_path):
    # through the installed console script, as a user runs it
    r = subprocess.run([sys.executable, "-m", "vanav.cli", "demo", "-q", "-o", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "dataset exp2: 150.0 s of IMU at 250 Hz" in r.stdout
    for f in ("report.md", "exp2-overview.png", "exp2-dropout-overview.png", "exp2/imu.csv", "exp2-dropout/tag_pose.csv"):
        assert (tmp_path / f).stat().st_size > 1000
    assert (tmp_path / "exp2-overview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
