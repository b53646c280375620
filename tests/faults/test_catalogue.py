"""The fault catalogue: bad input a hostile but realistic user brings, one case a row.

Each row builds its input in a fresh folder, runs the command line (or the Python API) on it,
and states what vanav must do: the exit status and the one line it prints (2 for bad input, never
a traceback or exit 1), the rows it skips and counts, and what it must not lose. Add a row for
every new fault found; the catalogue only grows.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import tomli_w

import vanav
from vanav.cli import main
from vanav.errors import DataWarning, InputError
from vanav.io.outputs import record_outputs
from vanav.streams import Table


@dataclass(frozen=True)
class Case:
    """One bad input: ``build(tmp, mission)`` makes it and returns the command line; ``rc`` and
    ``err`` (a regex on stderr, which must be one line when ``rc == 2``) are what vanav answers;
    ``after(tmp)`` checks what is left (nothing lost, the skip counted)."""

    name: str
    build: Callable[[Path, Path], list[str]]
    rc: int
    err: str = ""
    after: Callable[[Path], None] | None = None


@pytest.fixture(scope="session")
def mission_dir(tmp_path_factory) -> Path:
    """A 10-s tag-aided mission as a dataset directory (copied for each case)."""
    folder = tmp_path_factory.mktemp("mission") / "m"
    vanav.simulate("exp2", seed=1).between(40.0, 50.0).save(folder)
    return folder


def _copy(mission: Path, tmp: Path, name: str = "m") -> Path:
    return Path(shutil.copytree(mission, tmp / name))


def _edit_csv(folder: Path, name: str, row: int, col: str, value: str) -> None:
    """Set one cell of a stream's CSV (``row`` counts data rows from 0)."""
    f = folder / name
    lines = f.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[1 + row].split(",")
    cells[header.index(col)] = value
    lines[1 + row] = ",".join(cells)
    f.write_text("\n".join(lines) + "\n")


def _my_file_survives(path: Path) -> Callable[[Path], None]:
    def check(tmp: Path) -> None:
        assert (tmp / path).read_text() == "mine\n"
    return check


# -- data loss ---------------------------------------------------------------------------------------
def _bag_over_a_folder_of_mine(tmp, mission):
    (tmp / "r4").mkdir()
    (tmp / "r4" / "notes.txt").write_text("mine\n")
    return ["simulate", "exp2", "-o", str(tmp / "r4"), "--format", "mcap"]


def _forced_bag_over_a_folder_of_mine(tmp, mission):
    return _bag_over_a_folder_of_mine(tmp, mission) + ["--force"]


def _dataset_over_a_dataset(tmp, mission):
    _copy(mission, tmp)
    (tmp / "m" / "imu.csv").write_text((tmp / "m" / "imu.csv").read_text())
    return ["simulate", "exp2", "-o", str(tmp / "m")]


def _forced_dataset_over_my_dataset(tmp, mission):
    m = _copy(mission, tmp)
    record_outputs(tmp, ["m"])  # vanav wrote the dataset, then the user added a file to it
    (m / "notes.txt").write_text("mine\n")
    return ["simulate", "exp2", "-o", str(m), "--force"]


def _forced_dataset_over_a_dataset_vanav_did_not_write(tmp, mission):
    _copy(mission, tmp)  # the same files, but no manifest says vanav wrote them here
    return ["simulate", "exp2", "-o", str(tmp / "m"), "--force"]


def _forced_bag_over_my_recording(tmp, mission):
    (tmp / "rec.bag").write_text("mine\n")
    return ["simulate", "exp2", "-o", str(tmp / "rec.bag"), "--format", "bag1", "--force"]


def _outputs_of_mine(command: str, names: tuple[str, ...]):
    """A case: an output folder holding files of mine with the names ``command`` writes."""
    def build(tmp, mission):
        m = _copy(mission, tmp)
        (tmp / "out").mkdir()
        for n in names:
            (tmp / "out" / n).write_text("mine\n")
        argv = {"run": ["run", str(m)], "compare": ["compare", str(m), "--backends", "mekf"],
                "detect": ["detect", str(m)], "montecarlo": ["sweep", "montecarlo", "exp2", "--runs", "2", "--t-end", "3",
                                                            "--serial", "-q"]}[command]
        return argv + ["-o", str(tmp / "out")]
    return build


def _all_mine(names):
    def check(tmp):
        for n in names:
            assert (tmp / "out" / n).read_text() == "mine\n", n
    return check


def _unchanged_imu(tmp):
    assert len((tmp / "m" / "imu.csv").read_text().splitlines()) == 2501  # the 10-s mission, not exp2 of 150 s


# -- outputs --------------------------------------------------------------------------------------------
def _run_onto_a_file(tmp, mission):
    _copy(mission, tmp)
    (tmp / "out").write_text("mine\n")
    return ["run", str(tmp / "m"), "-o", str(tmp / "out")]


def _run_over_my_trajectory(tmp, mission):
    _copy(mission, tmp)
    (tmp / "out").mkdir()
    (tmp / "out" / "trajectory.csv").write_text("mine\n")
    return ["run", str(tmp / "m"), "-o", str(tmp / "out")]


def _run_under_a_file(tmp, mission):
    _copy(mission, tmp)
    (tmp / "afile").write_text("mine\n")
    return ["run", str(tmp / "m"), "-o", str(tmp / "afile" / "out")]


# -- values -------------------------------------------------------------------------------------------
def _nan_in_a_bag(tmp, mission):
    from vanav.io.bag import write_bag

    ds = vanav.load(mission)
    imu = ds.imu.data.copy()
    imu[[100, 700], 1] = np.nan
    bag = write_bag(dataclasses.replace(ds, imu=Table(ds.imu.columns, imu)), tmp / "m.bag", "bag1")
    vanav.save_suite(ds.suite, str(bag) + ".suite.toml")
    return ["run", str(bag), "-o", str(tmp / "out")]


def _no_nan_rows(tmp):
    tr = vanav.load_trajectory(tmp / "out")
    assert len(tr) > 2000 and np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.sigma))


def _zero_quaternion_in_tag_pose(tmp, mission):
    m = _copy(mission, tmp)
    for col in ("qw", "qx", "qy", "qz"):
        _edit_csv(m, "tag_pose.csv", 5, col, "0.0")
    return ["run", str(m), "-o", str(tmp / "out")]


def _not_positive_definite_tag_covariance(tmp, mission):
    m = _copy(mission, tmp)
    _edit_csv(m, "tag_pose.csv", 7, "cov_x_x", "-1.0")
    return ["run", str(m), "-o", str(tmp / "out")]


# -- settings and arguments ------------------------------------------------------------------------------
def _negative_seed(tmp, mission):
    return ["simulate", "exp2", "--seed", "-1", "-o", str(tmp / "s")]


def _negative_workers(tmp, mission):
    return ["sweep", "montecarlo", "exp2", "--runs", "2", "--t-end", "3", "--workers", "-4", "-o", str(tmp / "mc"), "-q"]


def _tune_on_no_seeds(tmp, mission):
    return ["sweep", "tune", "exp2", "--seeds", "0", "-o", str(tmp / "t"), "-q"]


def _with_suite(section: str, key: str, value, run: str = "run"):
    """A case: the mission with one suite key set (sections created as needed), then ``run``."""
    def build(tmp, mission):
        m = _copy(mission, tmp)
        data = tomllib.loads((m / "suite.toml").read_text())
        table = data
        for part in section.split("."):
            table = table.setdefault(part, {})
        table[key] = value
        (m / "suite.toml").write_text(tomli_w.dumps(data))
        if run == "info":
            return ["info", str(m)]
        backend = "fixed-lag" if section == "graph" else "mekf"
        return ["run", str(m), "--backend", backend, "-o", str(tmp / "out")]
    return build


def _replace_file(name: str, how: str):
    """A case: one of the mission's files replaced by a directory, a broken link or a link loop."""
    def build(tmp, mission):
        m = _copy(mission, tmp)
        f = m / name
        f.unlink()
        if how == "directory":
            f.mkdir()
        elif how == "dangling":
            f.symlink_to(m / "nowhere.csv")
        elif how == "fifo":
            os.mkfifo(f)
        elif how == "device":
            f.symlink_to("/dev/zero")
        else:  # a loop
            (m / "loop2").symlink_to(f)
            f.symlink_to(m / "loop2")
        return ["run", str(m), "-o", str(tmp / "out")]
    return build


def _csv_cell(name: str, row: int, col: str, value: str, blank_lines_before: int = 0):
    def build(tmp, mission):
        m = _copy(mission, tmp)
        _edit_csv(m, name, row, col, value)
        if blank_lines_before:
            lines = (m / name).read_text().splitlines()
            lines[1 + row:1 + row] = [""] * blank_lines_before
            (m / name).write_text("\n".join(lines) + "\n")
        return ["run", str(m), "-o", str(tmp / "out")]
    return build


def _with_bom(name: str):
    def build(tmp, mission):
        m = _copy(mission, tmp)
        (m / name).write_bytes(b"\xef\xbb\xbf" + (m / name).read_bytes())
        return ["run", str(m), "-o", str(tmp / "out")]
    return build


def _edited_suite(edit):
    """``vanav run`` of the mission with its suite.toml's table passed through ``edit``."""
    def build(tmp, mission):
        m = _copy(mission, tmp)
        data = tomllib.loads((m / "suite.toml").read_text())
        edit(data)
        (m / "suite.toml").write_text(tomli_w.dumps(data))
        return ["run", str(m), "-o", str(tmp / "out")]
    return build


def _without_section(section: str):
    return _edited_suite(lambda data: data.pop(section))


def _suite_text(text: str):
    def build(tmp, mission):
        m = _copy(mission, tmp)
        (m / "suite.toml").write_text((m / "suite.toml").read_text() + text)
        return ["run", str(m), "-o", str(tmp / "out")]
    return build


def _with_bundles(*bundles):
    """The suite's one [tags.layout] replaced by [[tags.bundle]] entries."""
    def edit(data):
        data["tags"].pop("layout", None)
        data["tags"]["bundle"] = list(bundles)
    return _edited_suite(edit)


def _bundle_column(value: str):
    """A ``bundle`` column in tag_pose.csv, ``value`` in its sixth row and 0 elsewhere."""
    def build(tmp, mission):
        m = _copy(mission, tmp)
        f = m / "tag_pose.csv"
        lines = f.read_text().splitlines()
        lines = [lines[0] + ",bundle"] + [ln + ("," + value if i == 5 else ",0") for i, ln in enumerate(lines[1:])]
        f.write_text("\n".join(lines) + "\n")
        return ["run", str(m), "-o", str(tmp / "out")]
    return build


def _misspelt_dvl_topic(tmp, mission):
    from vanav.io.bag import write_bag

    ds = vanav.load(mission)
    bag = write_bag(ds, tmp / "m.bag", "bag1")
    suite = ds.suite.replace(topics=dataclasses.replace(ds.suite.topics, dvl="/imu/dvl"))
    vanav.save_suite(suite, tmp / "s.toml")
    return ["run", str(bag), "--suite", str(tmp / "s.toml"), "-o", str(tmp / "out")]


def _graph_with(section, key, value):
    plain = _with_suite(section, key, value)

    def build(tmp, mission):
        argv = plain(tmp, mission)
        return argv[:2] + ["--backend", "fixed-lag"] + argv[4:]
    return build


def _repeated_stamp(tmp, mission):
    m = _copy(mission, tmp)
    lines = (m / "dvl.csv").read_text().splitlines()
    lines.insert(12, lines[11])
    (m / "dvl.csv").write_text("\n".join(lines) + "\n")
    return ["run", str(m), "-o", str(tmp / "out")]


def _images_between_backwards(tmp, mission):
    return ["simulate", "exp2", "-o", str(tmp / "x"), "--images", "--images-between", "50", "40"]


def _plan_file(data: bytes):
    """A case: ``vanav run`` of the mission with a --plan file of these bytes."""
    def build(tmp, mission):
        (tmp / "plan.csv").write_bytes(data)
        return ["run", str(mission), "--plan", str(tmp / "plan.csv"), "-q", "-o", str(tmp / "out")]
    return build


def _plan_fifo(tmp, mission):
    os.mkfifo(tmp / "plan.csv")
    return ["run", str(mission), "--plan", str(tmp / "plan.csv"), "-q", "-o", str(tmp / "out")]


def _nothing_written(name: str):
    def check(tmp):
        assert not (tmp / name).exists()
    return check


def _t0_ns(m: Path) -> int:
    return tomllib.loads((m / "suite.toml").read_text())["dataset"]["t0_ns"]


def _to_ns(m: Path, name: str, header_t: str = "t", drop_t0: bool = False) -> None:
    """A stream's stamps as integer nanoseconds on the suite's clock (``t0_ns + t``)."""
    t0 = _t0_ns(m)
    lines = (m / name).read_text().splitlines()
    out = [header_t + lines[0][1:]]
    for ln in lines[1:]:
        t, rest = ln.split(",", 1)
        out.append(f"{t0 + round(float(t) * 1e9)},{rest}")
    (m / name).write_text("\n".join(out) + "\n")


def _every_stream_ns(m: Path, header_t: str) -> None:
    for f in sorted(m.glob("*.csv")):
        _to_ns(m, f.name, header_t)
    # and without the suite's t0_ns: t = 0 at the first IMU stamp
    toml = (m / "suite.toml").read_text()
    (m / "suite.toml").write_text(re.sub(r"(?m)^t0_ns = .*$", "", toml))


def _ns_stamps(tmp, mission):
    m = _copy(mission, tmp)
    _every_stream_ns(m, "t")
    return ["run", str(m), "-o", str(tmp / "out")]


def _ns_column(tmp, mission):
    m = _copy(mission, tmp)
    _every_stream_ns(m, "t_ns")
    return ["run", str(m), "-o", str(tmp / "out")]


def _same_run_on_the_epoch_clock(tmp):
    """Nanosecond stamps give the run of the seconds file, on the original clock."""
    tum = np.loadtxt(tmp / "out" / "trajectory.tum")
    t0 = _t0_ns(tmp / "m") * 1e-9 if "t0_ns" in (tmp / "m" / "suite.toml").read_text() else None
    assert t0 is None and 1.5e9 < tum[0, 0] < 1.8e9
    csv = np.genfromtxt(tmp / "out" / "trajectory.csv", delimiter=",", names=True)
    assert csv["t"][0] < 0.01 and csv["t"][-1] > 9.0


def _ns_imu_seconds_dvl(tmp, mission):
    m = _copy(mission, tmp)
    _to_ns(m, "imu.csv")
    return ["run", str(m), "-o", str(tmp / "out")]


# -- foreign inputs and evaluation (found by a newcomer's walk and a hostile sweep) ------------------
def _truth_tum(mission: Path, tmp: Path, edit=None) -> Path:
    """The mission's truth as a TUM file (NED), one row edited by ``edit(rows)``."""
    tab = np.genfromtxt(mission / "truth.csv", delimiter=",", names=True)
    t_abs = tab["t"] + _t0_ns(mission) * 1e-9  # TUM files are on the epoch clock
    rows = np.column_stack([t_abs, tab["n"], tab["e"], tab["d"], tab["qx"], tab["qy"], tab["qz"], tab["qw"]])
    if edit is not None:
        rows = edit(rows)
    path = tmp / "est.tum"
    np.savetxt(path, rows)
    return path


def _rpe_negative(tmp, mission):
    return ["eval", str(_truth_tum(mission, tmp)), str(mission), "--rpe-delta", "-5"]


def _tum_nan_row(tmp, mission):
    def edit(r):
        r[100, 1:4] = np.nan
        return r
    return ["eval", str(_truth_tum(mission, tmp, edit)), str(mission)]


def _tum_degenerate_se3(tmp, mission):
    def edit(r):
        r = r[:3].copy()
        r[:, 1:4] = [1.0, 2.0, 3.0]
        return r
    return ["eval", str(_truth_tum(mission, tmp, edit)), str(mission), "--align", "se3"]


def _empty_tum(tmp, mission):
    (tmp / "e.tum").write_text("")
    return ["eval", str(tmp / "e.tum"), str(mission)]


def _garbage_sibling_tum(tmp, mission):
    est = tmp / "est"
    vanav.run(vanav.load(mission)).save(est)
    (est / "trajectory.tum").write_text("garbage here\n")
    return ["eval", str(est), str(mission)]


def _edited_trajectory(tmp, mission, lines_at: tuple, column: str, cell: str) -> Path:
    """The mission's MEKF trajectory saved with one column's cell replaced on some file lines."""
    est = tmp / "est"
    vanav.run(vanav.load(mission)).save(est)
    f = est / "trajectory.csv"
    lines = f.read_text().splitlines()
    header = lines[0].split(",")
    for k in lines_at:
        cells = lines[k].split(",")
        cells[header.index(column)] = cell
        lines[k] = ",".join(cells)
    f.write_text("\n".join(lines) + "\n")
    return est


def _nonunit_quaternion_in_trajectory(tmp, mission):
    return ["eval", str(_edited_trajectory(tmp, mission, (5, 6), "qw", "0.5")), str(mission)]


def _camchain_entry_not_a_mapping(tmp, mission):
    (tmp / "c.yaml").write_text("cam0: null\n")
    return ["suite", "import", "--kalibr-camchain", str(tmp / "c.yaml"), "-o", str(tmp / "s.toml")]


def _camchain_zero_focal_length(tmp, mission):
    (tmp / "c.yaml").write_text("cam0:\n  camera_model: pinhole\n  intrinsics: [0, 460, 362, 246]\n"
                                "  distortion_model: radtan\n  distortion_coeffs: [0, 0, 0, 0]\n  resolution: [752, 480]\n")
    return ["suite", "import", "--kalibr-camchain", str(tmp / "c.yaml"), "-o", str(tmp / "s.toml")]


def _t_ns_beyond_int64(tmp, mission):
    m = _copy(mission, tmp)
    _every_stream_ns(m, "t_ns")
    _edit_csv(m, "imu.csv", 3, "t_ns", "99999999999999999999999")
    return ["info", str(m)]


def _t_ns_in_microseconds(tmp, mission):
    m = _copy(mission, tmp)
    t0 = _t0_ns(m)
    for f in sorted(m.glob("*.csv")):
        lines = f.read_text().splitlines()
        out = ["t_ns" + lines[0][1:]] + [f"{(t0 + round(float(r.split(',', 1)[0]) * 1e9)) // 1000},{r.split(',', 1)[1]}"
                                         for r in lines[1:]]
        f.write_text("\n".join(out) + "\n")
    return ["info", str(m)]


def _milliseconds_in_t(tmp, mission):
    m = _copy(mission, tmp)
    f = m / "imu.csv"
    lines = f.read_text().splitlines()
    f.write_text("\n".join([lines[0]] + [f"{float(r.split(',', 1)[0]) * 1e3!r},{r.split(',', 1)[1]}" for r in lines[1:]])
                 + "\n")
    return ["info", str(m)]


def _t_ns_repeats(tmp, mission):
    m = _copy(mission, tmp)
    _every_stream_ns(m, "t_ns")
    lines = (m / "imu.csv").read_text().splitlines()
    lines[6] = lines[5].split(",", 1)[0] + "," + lines[6].split(",", 1)[1]
    (m / "imu.csv").write_text("\n".join(lines) + "\n")
    return ["info", str(m)]


def _tag_poses_in_the_other_convention(tmp, mission):
    m = _copy(mission, tmp)
    f = m / "tag_pose.csv"
    lines = f.read_text().splitlines()
    header = lines[0].split(",")
    j = header.index("z")
    out = [lines[0]]
    for r in lines[1:]:
        cells = r.split(",")
        cells[j] = repr(-float(cells[j]))
        out.append(",".join(cells))
    f.write_text("\n".join(out) + "\n")
    return ["run", str(m), "-o", str(tmp / "out")]


_BEAMS: dict = {}


def _beam_mission(tmp: Path) -> Path:
    """15 s over the rock shoal (exp1-shoal), whose flanks lose single beams: dvl.csv has beams."""
    if "ds" not in _BEAMS:
        _BEAMS["ds"] = vanav.simulate("exp1-shoal", seed=0).between(30.0, 45.0)
    return _BEAMS["ds"].save(tmp / "b")


def _partial_row(m: Path) -> tuple[int, int]:
    """A partial ping of dvl.csv (data row) and one of its valid beams."""
    lines = (m / "dvl.csv").read_text().splitlines()
    header = lines[0].split(",")
    for i, line in enumerate(lines[1:]):
        cells = line.split(",")
        ok = [k for k in range(4) if cells[header.index(f"beam{k}_valid")] == "1"]
        if cells[header.index("valid")] == "0" and len(ok) == 3:
            return i, ok[0]
    raise AssertionError("no partial ping")


def _bad_beam(value: str, column: str = "beam{k}"):
    def build(tmp, mission):
        m = _beam_mission(tmp)
        row, k = _partial_row(m)
        _edit_csv(m, "dvl.csv", row, column.format(k=k), value)
        return ["run", str(m), "-o", str(tmp / "out")]
    return build


def _beams_kept(tmp):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        back = vanav.load(tmp / "b")
    assert len(back.dvl) == len(_BEAMS["ds"].dvl)  # the ping kept; only its one beam left out
    ok = back.dvl[[f"beam{k}_valid" for k in range(4)]] > 0.5
    assert ok.sum() == (_BEAMS["ds"].dvl[[f"beam{k}_valid" for k in range(4)]] > 0.5).sum() - 1


def _bag_ping_against_its_beams(tmp, mission):
    from vanav.io.bag import write_bag

    ds = vanav.simulate("exp1-shoal", seed=0).between(30.0, 45.0)
    data = ds.dvl.data.copy()
    full = np.flatnonzero(ds.dvl["valid"] > 0.5)
    data[full[5], ds.dvl.columns.index("vx")] += 0.5  # the velocity no longer the solution of its beams
    bag = write_bag(dataclasses.replace(ds, dvl=Table(ds.dvl.columns, data)), tmp / "m.mcap", "mcap")
    return ["run", str(bag), "-o", str(tmp / "out")]


def _alert_cell(cell: str, column: str = "alert"):
    def build(tmp, mission):
        return ["eval", str(_edited_trajectory(tmp, mission, (5,), column, cell)), str(mission)]
    return build


def _preset(tmp, mission, preset):
    """The mission copied with ``[integrity] preset`` set (for a second key on top)."""
    m = _copy(mission, tmp, "p")
    data = tomllib.loads((m / "suite.toml").read_text())
    data.setdefault("integrity", {})["preset"] = preset
    (m / "suite.toml").write_text(tomli_w.dumps(data))
    return m


def _live(*extra):
    def build(tmp, mission):
        return ["live", "--replay", str(mission), "--foxglove", "off", "-q", *extra]
    return build


def _live_record_exists(tmp, mission):
    (tmp / "r.mcap").write_bytes(b"not mine")
    return _live("--record", str(tmp / "r.mcap"))(tmp, mission)


def _live_record_exists_after(tmp):
    assert (tmp / "r.mcap").read_bytes() == b"not mine"  # nothing replaced


def _live_bad_graph(tmp, mission):
    import shutil

    shutil.copytree(mission, tmp / "m")
    with open(tmp / "m" / "suite.toml", "a", encoding="utf-8") as fh:
        fh.write("\n[graph]\nkeyframe_hz = 0\n")
    return ["live", "--replay", str(tmp / "m"), "--foxglove", "off", "-q", "--backends", "mekf,fixed-lag"]


CASES = [
    Case("run: an unknown backend (was argparse's usage block and a line of its own)",
         lambda tmp, m: ["run", str(m), "--backend", "ekf", "-o", str(tmp / "o")], 2,
         r"^vanav: error: argument --backend: invalid choice: 'ekf' .*\(see vanav run --help\)\n$"),
    Case("eval: a negative RPE distance", _rpe_negative, 2, r"--rpe-delta -5: must be > 0 metres"),
    Case("live: a speed of 1e-300 (was thread tracebacks)", _live("--speed", "1e-300"), 2,
         r"--speed 1e-300: must be a number from 0.01 to 1000"),
    Case("live: a backend list with an empty or repeated entry (was accepted)", _live("--backends", "mekf,,"), 2,
         r"--backends mekf,,: give mekf"),
    Case("live: a fixed-lag smoother with a bad [graph] setting, before any work", _live_bad_graph, 2,
         r"\[graph\] keyframe_hz: 0 is not in \[0.1, 1000\]"),
    Case("live: --record onto an existing file (pointed to a --force live lacks)", _live_record_exists, 2,
         r"r.mcap: exists \(or its .part\); give another name", after=_live_record_exists_after),
    Case("eval: a NaN row in a TUM file (was RMSE nan, exit 0)", _tum_nan_row, 0,
         r"est.tum: dropped 1 row\(s\) with NaN/Inf or empty values \(line 101\)"),
    Case("eval: SE(3) alignment of positions on one point (was an internal error)", _tum_degenerate_se3, 2,
         r"se3 alignment: the paired positions do not determine a rotation"),
    Case("eval: an empty TUM file (was two lines)", _empty_tum, 2, r"e.tum: empty"),
    Case("eval: garbage in the trajectory.tum beside a trajectory.csv (was an internal error)", _garbage_sibling_tum, 0,
         r"trajectory.tum: not a TUM file: the clock of .*trajectory.csv is taken as the reference's"),
    Case("eval: non-unit quaternions in a trajectory.csv (were used as they are)", _nonunit_quaternion_in_trajectory, 0,
         r"2 row\(s\) with a quaternion norm off 1 by more than 0.01 \(line 6, 7\): marked invalid"),
    Case("suite import: a camchain entry that is not a mapping (was an internal error)", _camchain_entry_not_a_mapping,
         2, r"c.yaml: cam0: not a camera entry"),
    Case("suite import: a zero focal length (wrote a suite vanav rejects)", _camchain_zero_focal_length, 2,
         r"cam0: intrinsics \(fu, fv\): 0 is not a positive number"),
    Case("t_ns beyond int64 (was an internal error)", _t_ns_beyond_int64, 2, r"imu.csv: column 't_ns': a stamp beyond int64"),
    Case("t_ns that are microseconds (was 0.1 s of IMU at 246724 Hz, exit 0)", _t_ns_in_microseconds, 2,
         r"imu.csv: column 't_ns' starts at \d+ ns, far from \[dataset\] t0_ns"),
    Case("milliseconds in a t column", _milliseconds_in_t, 2,
         r"imu.csv: its stamps, read as seconds, put the IMU at 0.25 Hz, but \[imu\] rate_hz is 250"),
    Case("a repeated t_ns names the column and the stamp", _t_ns_repeats, 2,
         r"imu.csv: line 7, column 't_ns': \d+ repeats the previous \d+ \(timestamps must increase\)"),
    Case("tag poses of the other convention (was 18 m of error, exit 0)", _tag_poses_in_the_other_convention, 2,
         r"tag_pose: the camera is behind the tag wall \(z > 0 in the bundle frame\) in 100% of the bundle poses"),
    Case("a bag written over a folder of mine", _bag_over_a_folder_of_mine, 2, r"r4: exists; vanav does not overwrite",
         _my_file_survives(Path("r4/notes.txt"))),
    Case("a forced bag over a folder that is not a bag", _forced_bag_over_a_folder_of_mine, 2, r"r4: is not a bag",
         _my_file_survives(Path("r4/notes.txt"))),
    Case("simulate over an existing dataset", _dataset_over_a_dataset, 2, r"m: exists; .*--force", _unchanged_imu),
    Case("a forced dataset over a folder with a file of mine", _forced_dataset_over_my_dataset, 2,
         r"holds 'notes.txt', which vanav did not write", _my_file_survives(Path("m/notes.txt"))),
    Case("a forced dataset over one vanav did not write", _forced_dataset_over_a_dataset_vanav_did_not_write, 2,
         r"m: is not a dataset vanav wrote", _unchanged_imu),
    Case("a forced bag over a recording of mine named .bag", _forced_bag_over_my_recording, 2,
         r"rec.bag: is a bag vanav did not write", _my_file_survives(Path("rec.bag"))),
    Case("run -o over my .tum files", _outputs_of_mine("run", ("truth.tum", "trajectory.tum")), 2,
         r"\.tum: exists and is not a vanav output", _all_mine(("truth.tum", "trajectory.tum"))),
    Case("compare -o over my report and trajectories", _outputs_of_mine("compare", ("report.md", "comparison.csv")), 2,
         r"(report.md|comparison.csv): exists and is not a vanav output", _all_mine(("report.md", "comparison.csv"))),
    Case("sweep -o over my summary", _outputs_of_mine("montecarlo", ("summary.md", "montecarlo.csv")), 2,
         r"(summary.md|montecarlo.csv): exists and is not a vanav output", _all_mine(("summary.md", "montecarlo.csv"))),
    Case("run -o onto an existing file", _run_onto_a_file, 2, r"out: exists and is not a folder",
         _my_file_survives(Path("out"))),
    Case("run -o over a trajectory.csv vanav did not write", _run_over_my_trajectory, 2,
         r"trajectory.csv: exists and is not a vanav output", _my_file_survives(Path("out/trajectory.csv"))),
    Case("run -o under a file", _run_under_a_file, 2, r"cannot write there", _my_file_survives(Path("afile"))),
    Case("two NaN accelerometer samples in a bag", _nan_in_a_bag, 0,
         r"m\.bag:/adis_imu: dropped 2 row\(s\) with NaN/Inf or empty values \(message 100, 700\)", _no_nan_rows),
    Case("a zero quaternion in tag_pose.csv", _zero_quaternion_in_tag_pose, 0,
         r"tag_pose.csv: dropped 1 row\(s\) with a quaternion norm off 1 .*\(line 7\)", _no_nan_rows),
    Case("a covariance in tag_pose.csv that is not positive definite", _not_positive_definite_tag_covariance, 0,
         r"tag_pose.csv: dropped 1 row\(s\) with a covariance that is not positive definite \(line 9\)", _no_nan_rows),
    Case("a negative reported accuracy in rtk.csv: the covariance unknown, the row kept", _csv_cell("rtk.csv", 3, "syaw", "-0.01"), 0,
         r"rtk.csv: 1 row\(s\) with an unusable reported uncertainty in sroll..syaw \(left out as unknown; the rows kept\) \(line 5\)"),
    Case("simulate --seed -1", _negative_seed, 2, r"--seed -1"),
    Case("sweep --workers -4", _negative_workers, 2, r"--workers -4"),
    Case("sweep tune --seeds 0", _tune_on_no_seeds, 2, r"--seeds 0"),
    # settings: range- and type-checked where they are read, one line naming the key
    Case("[mekf] max_imu_dt_s = 0 (never finished)", _with_suite("mekf", "max_imu_dt_s", 0.0), 2,
         r"\[mekf\] max_imu_dt_s: 0.0 must be > 0"),
    Case('[mekf] max_imu_dt_s = "fast" (a numba TypingError)', _with_suite("mekf", "max_imu_dt_s", "fast"), 2,
         r"\[mekf\] max_imu_dt_s: expected a number, got 'fast'"),
    Case("[graph] max_imu_dt_s = 0", _with_suite("graph", "max_imu_dt_s", 0.0), 2, r"\[graph\] max_imu_dt_s: 0.0 must be > 0"),
    Case("[mekf] dr_accel_psd = -10", _with_suite("mekf", "dr_accel_psd", -10.0), 2, r"dr_accel_psd: -10.0 must be in"),
    Case("[mekf] gravity_sigma = -1", _with_suite("mekf", "gravity_sigma", -1.0), 2, r"gravity_sigma: -1.0 must be > 0"),
    Case("[mekf] dropout_after_s = -5", _with_suite("mekf", "dropout_after_s", -5.0), 2, r"dropout_after_s: -5.0 must be in"),
    Case("[mekf] an unknown key", _with_suite("mekf", "dropout_after", 2.0), 2, r"unknown key\(s\) dropout_after \(did you mean dropout_after_s\?\)"),
    Case("accel_noise_density = 1e308 (overflow)", _with_suite("imu", "accel_noise_density", 1e308), 2,
         r"\[imu\] accel_noise_density: 1e\+308 must be in \[0, 10\]"),
    Case("sigma_p_m = 1e200 (overflow)", _with_suite("initial_state", "sigma_p_m", 1e200), 2, r"sigma_p_m: 1e\+200 must be in"),
    Case("an initial yaw of 1e300 deg", _with_suite("initial_state", "rpy_deg", [0.0, 0.0, 1e300]), 2,
         r"rpy_deg: .* must be in \[-360, 360\] degrees"),
    Case("sigma_cm_s, an unknown key, is warned about", _with_suite("dvl", "sigma_cm_s", 1.0, "info"), 0,
         r"\[dvl\] sigma_cm_s: unknown key, kept but not used \(did you mean sigma_m_s\?\)"),
    Case("rate_khz, an unknown key, is warned about", _with_suite("imu", "rate_khz", 0.25, "info"), 0,
         r"\[imu\] rate_khz: unknown key, kept but not used \(did you mean rate_hz\?\)"),
    Case("two bundles share tag 1", _with_bundles({"name": "a", "layout": {"0": [0, 0, 0], "1": [1, 0, 0]}},
                                                  {"name": "b", "layout": {"1": [0, 0, 0], "5": [1, 0, 0]}}), 2,
         r"\[\[tags.bundle\]\] 'b' layout: tag id 1 is also in bundle 'a' \(tag IDs must be unique"),
    Case("a bundle of one tag", _with_bundles({"name": "a", "layout": {"0": [0, 0, 0]}}), 2,
         r"\[\[tags.bundle\]\] 'a' layout: 1 tag; a bundle needs at least two"),
    Case("a bundle without a name", _with_bundles({"layout": {"0": [0, 0, 0], "1": [1, 0, 0]}}), 2,
         r"\[\[tags.bundle\]\] #1: no name"),
    Case("[tags.layout] and [[tags.bundle]] both", _suite_text('\n[[tags.bundle]]\nname = "x"\n'
                                                              'layout = { "8" = [0, 0, 0], "9" = [1, 0, 0] }\n'), 2,
         r"\[tags\] layout: give the tags either in \[tags.layout\] \(one bundle\) or in \[\[tags.bundle\]\]"),
    Case("a bundle number of 1.5 in tag_pose.csv", _bundle_column("1.5"), 0,
         r"tag_pose.csv: dropped 1 row\(s\) with 'bundle' not a whole number in \[0, 1e6\] \(line 7\)", _no_nan_rows),
    Case('tag layout keys "2" and "02"', _with_suite("tags.layout", "02", [5.0, 0.0, 0.0]), 2,
         r'tag id 2 appears twice \(as "2" and "02"\)'),
    Case("no [imu] section (NEES 27371 with exit 0, no word)", _without_section("imu"), 0,
         r"no \[imu\] section; using the paper's ADIS16490 noise densities", _no_nan_rows),
    Case("a misspelt DVL topic drops the sensor (4 m instead of 5 cm, no word)", _misspelt_dvl_topic, 0,
         r"no topic /imu/dvl \(\[topics\] dvl\), but /dvl/data has a type vanav reads as dvl: .* left out \(set \[topics\] dvl = '/dvl/data'\)"),
    Case("gyro_noise_density = 0 for a factor graph (200 restarts)", _graph_with("imu", "gyro_noise_density", 0.0), 2,
         r"\[imu\] gyro_noise_density = 0: the factor graphs need a white-noise density above 0"),
    Case("t_acc_s = 1e-9 (4987 of 5000 rows invalid)", _with_suite("imu", "t_acc_s", 1e-9), 2,
         r"\[imu\] t_acc_s: 1e-09 must be in \[1, 1e\+09\] s"),
    Case("[[mekf]] as an array of tables (exit 1)", _suite_text("\n[[mekf]]\ndropout_after_s = 1.0\n"), 2,
         r"suite \[mekf\]: expected a table"),
    Case('[mekf] aids = "dvl" (read as d, v, l)', _with_suite("mekf", "aids", "dvl"), 2, r"aids: expected a list of stream names"),
    Case("[dvl] max_altitude_m below min_altitude_m (every sample rejected)", _with_suite("dvl", "max_altitude_m", 0.01), 2,
         r"min_altitude_m = 0.05 is not below max_altitude_m = 0.01"),
    Case("a repeated stamp in dvl.csv names plain numbers", _repeated_stamp, 2,
         r"dvl.csv: line 13, column 't': [0-9.]+ repeats the previous t = [0-9.]+ \(timestamps must increase\)"),
    Case("--images-between 50 40 (exit 1 after writing)", _images_between_backwards, 2,
         r"--images-between 50 40: give 0 <= T0 < T1 seconds", _nothing_written("x")),
    Case("sweep --t-end nan (exit 1)", lambda tmp, m: ["sweep", "montecarlo", "exp2", "--runs", "2", "--t-end", "nan",
                                                     "--serial", "-q", "-o", str(tmp / "mc")], 2, r"--t-end nan"),
    Case("a malformed --scheduler (exit 1)", lambda tmp, m: ["sweep", "montecarlo", "exp2", "--runs", "2", "--t-end", "3",
                                                           "--scheduler", "not a url", "-q", "-o", str(tmp / "mc")], 2,
         r"--scheduler not a url: not a scheduler address"),
    Case("a typo in [mekf] gates (dvll) silently ignored", _with_suite("mekf", "gates", {"dvll": 0.99}), 2,
         r"\[mekf\] gates.dvll: not a sensor"),
    Case('[mekf] gates = { dvl = "abc" } (exit 1)', _with_suite("mekf", "gates", {"dvl": "abc"}), 2,
         r"\[mekf\] gates.dvl: 'abc' is not a probability in \(0, 1\)"),
    Case("[mekf] gates = 0.999, not a table (exit 1)", _with_suite("mekf", "gates", 0.999), 2,
         r"\[mekf\] gates: 0.999 is not a table of probabilities per sensor"),
    Case("[mekf] gates = { dvl = 0.01 } read as a false-alarm rate (1526 of 1540 pings refused, exit 0)",
         _with_suite("mekf", "gates", {"dvl": 0.01}), 2,
         r"\[mekf\] gates.dvl: 0.01 would refuse 99 % of consistent samples; the gate is the probability that one passes"),
    # the planned motion the trust time is predicted along
    Case("a --plan file that is not UTF-8 (exit 1)", _plan_file(b"t,vn,ve\n0,\xff,0\n"), 2,
         r"plan.csv: cannot read the plan \(not UTF-8 text: byte 10\)", _nothing_written("out")),
    Case("a --plan file going back in time", _plan_file(b"t,vn,ve\n0,1,0\n-1,1,0\n"), 2,
         r"plan.csv: line 3: time -1 does not increase \(previous 0\)", _nothing_written("out")),
    Case("a pipe as --plan (hung)", _plan_fifo, 2, r"plan.csv: cannot read the plan \(not a regular file\)",
         _nothing_written("out")),
    Case("simulate --plan onto the mission's own dvl.csv (overwrote it, exit 0)",
         lambda tmp, m: ["simulate", "exp2", "-q", "-o", str(tmp / "d"), "--plan", str(tmp / "d" / "dvl.csv")], 2,
         r"is the simulated mission's own output", _nothing_written("d")),
    Case("simulate --plan under a file (exit 1 after writing the mission)",
         lambda tmp, m: (tmp / "f").write_text("x") and ["simulate", "exp2", "-q", "-o", str(tmp / "d"), "--plan",
                                                         str(tmp / "f" / "p.csv")], 2,
         r"cannot write there \(.*f is not a folder\)", _nothing_written("d")),
    Case("nanosecond stamps in a dataset's t columns (read as 6e10 s at 0 Hz)", _ns_stamps, 0,
         r"imu.csv: read column 't' \(samples 4e\+06 apart: nanosecond stamps\) as nanoseconds", _same_run_on_the_epoch_clock),
    Case("a t_ns column in every stream", _ns_column, 0, r"imu.csv: read column 't_ns' as nanoseconds",
         _same_run_on_the_epoch_clock),
    Case("nanoseconds in imu.csv, seconds in dvl.csv", _ns_imu_seconds_dvl, 2,
         r"dvl.csv: column 't': .* on imu.csv's nanosecond clock"),
    # beam-level DVL: a beam that cannot be used is left out, its ping and the other beams kept
    Case("a NaN beam in dvl.csv", _bad_beam("nan"), 0,
         r"dvl.csv: 1 row\(s\) with a non-finite or impossible beam\d \(that beam left out; the rows kept\)", _beams_kept),
    Case("a beam of 500 m/s in dvl.csv", _bad_beam("500"), 0, r"non-finite or impossible beam\d \(that beam left out", _beams_kept),
    Case("a beam lock flag of 2 in dvl.csv", _bad_beam("2", "beam{k}_valid"), 0,
         r"non-finite or impossible beam\d \(that beam left out", _beams_kept),
    Case("a bag ping whose velocity contradicts its beams (was used through the beams)", _bag_ping_against_its_beams, 0,
         r"/dvl/data: 1 row\(s\) with a velocity inconsistent with its beams \(marked invalid, beams and all; the rows kept\) "
         r"\(message 5\)"),
    # integrity settings and columns
    Case("[integrity] limit_m = -1", _with_suite("integrity", "limit_m", -1.0), 2, r"\[integrity\] limit_m: -1.0 must be in"),
    Case("[integrity] limit_m = 1 with preset imo-d (0.1 m)",
         lambda tmp, m: _with_suite("integrity", "limit_m", 1.0)(tmp, _preset(tmp, m, "imo-d")), 2,
         r"\[integrity\] limit_m: 1.0 disagrees with preset 'imo-d'"),
    Case("[integrity] preset = imo-z", _with_suite("integrity", "preset", "imo-z"), 2,
         r"\[integrity\] preset: 'imo-z' is not one of dnv, imo-c, imo-d"),
    Case("an alert of 2 in a trajectory.csv", _alert_cell("2"), 2, r"trajectory.csv: line 6, column 'alert': '2' is not 0 or 1"),
    Case("an alert of x in a trajectory.csv", _alert_cell("x"), 2, r"trajectory.csv: line 6, column 'alert': 'x' is not a number"),
    Case("a trust_s of -5 in a trajectory.csv", _alert_cell("-5", "trust_s"), 2, r"trajectory.csv: line 6, column 'trust_s': '-5' is negative"),
    # files that exist but cannot be read: an error naming them, never a silently missing stream
    Case("imu.csv is a directory", _replace_file("imu.csv", "directory"), 2, r"imu.csv: cannot be read \(Is a directory\)"),
    Case("a dangling dvl.csv link", _replace_file("dvl.csv", "dangling"), 2, r"dvl.csv: a symbolic link to nothing"),
    Case("dvl.csv a named pipe (a read hung for ever)", _replace_file("dvl.csv", "fifo"), 2, r"dvl.csv: not a regular file"),
    Case("gnss.csv a link to /dev/zero (24 GB and the OOM killer)", _replace_file("gnss.csv", "device"), 2,
         r"gnss.csv: not a regular file"),
    Case("a link loop on tag_pose.csv", _replace_file("tag_pose.csv", "loop"), 2, r"tag_pose.csv: cannot be read \(Too many levels"),
    Case("a link loop on suite.toml", _replace_file("suite.toml", "loop"), 2, r"suite.toml: cannot be read \(Too many levels"),
    # parsing
    Case("abc after two blank lines", _csv_cell("imu.csv", 5, "az", "abc", blank_lines_before=2), 2,
         r"imu.csv: line 9, column 'az': 'abc' is not a number"),
    Case("0_1 is not a number", _csv_cell("imu.csv", 5, "ax", "0_1"), 2, r"imu.csv: line 7, column 'ax': '0_1' is not a number"),
    Case("a UTF-8 byte-order mark (as spreadsheets write)", _with_bom("imu.csv"), 0,
         r"imu.csv: skipped the UTF-8 byte-order mark at its start", _no_nan_rows),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_fault(case: Case, mission_dir, tmp_path, capsys):
    argv = case.build(tmp_path, mission_dir)
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == case.rc, err
    assert re.search(case.err, err), err
    if rc == 2:
        lines = [ln for ln in err.splitlines() if ln.startswith("vanav: error:")]
        assert len(lines) == 1 and "Traceback" not in err, err
    if case.after is not None:
        case.after(tmp_path)


# -- the Python API ---------------------------------------------------------------------------------------
def test_tag_poses_of_a_bundle_the_suite_does_not_have_are_counted_and_not_used(mission_dir):
    """A ``bundle`` column naming bundle 4 of a suite with one: those rows are rejected as
    ``unknown_bundle`` (counted, in the run's summary), the others used as before."""
    ds = vanav.load(mission_dir)
    tp = ds.tag_pose
    b = np.zeros(len(tp))
    b[::3] = 4
    odd = dataclasses.replace(ds, tag_pose=Table(tp.columns + ("bundle",), np.column_stack([tp.data, b])))
    tr = vanav.run(odd)
    c = tr.stats.streams["tags"]
    assert c.rejected["unknown_bundle"] == int(np.sum(b == 4)) and c.total == len(tp)
    assert "unknown_bundle" in tr.stats.summary(tr.t, tr.mode)
    ref = vanav.run(dataclasses.replace(ds, tag_pose=tp.mask(b != 4)))
    np.testing.assert_array_equal(tr.p, ref.p)  # exactly as if those rows were not there


@pytest.mark.parametrize("fault,reason", [("id", "unknown_tag"), ("u0", "off_image"), ("mirror", "bad_quad")])
def test_a_tag_detection_the_corner_factors_cannot_use_is_counted_and_changes_nothing(mission_dir, tmp_path, capsys,
                                                                                         fault, reason):
    """One row of ``tag_detections.csv`` with a tag of no bundle, a corner off the image, or its
    corners mirrored (the order of a tag seen from behind): ``vanav run --backend batch`` says
    it in the summary, and the trajectory is bit for bit that of the mission without the row."""
    m = _copy(mission_dir, tmp_path, "m")
    lines = (m / "tag_detections.csv").read_text().splitlines()
    header = lines[0].split(",")
    t = [ln.split(",")[0] for ln in lines[1:]]
    k = next(i for i in range(len(t) - 1) if t[i] == t[i - 1] and t[i] != t[i + 1]) + 1  # last of a frame's rows
    row = lines[k].split(",")
    if fault == "id":
        row[header.index("id")] = "99"
    elif fault == "u0":
        row[header.index("u0")] = "5000.0"
    else:  # corners 1 and 3 swapped: wound clockwise on screen
        for a, b in (("u1", "u3"), ("v1", "v3")):
            i, j = header.index(a), header.index(b)
            row[i], row[j] = row[j], row[i]
    (m / "tag_detections.csv").write_text("\n".join(lines[:k] + [",".join(row)] + lines[k + 1:]) + "\n")
    assert main(["run", str(m), "--backend", "batch", "-o", str(tmp_path / "out")]) == 0
    assert re.search(rf"rejected: {reason} 1\b", capsys.readouterr().out)
    ref = _copy(mission_dir, tmp_path, "ref")
    (ref / "tag_detections.csv").write_text("\n".join(lines[:k] + lines[k + 1:]) + "\n")
    assert main(["run", str(ref), "--backend", "batch", "-o", str(tmp_path / "out_ref")]) == 0
    a, b = vanav.load_trajectory(tmp_path / "out"), vanav.load_trajectory(tmp_path / "out_ref")
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.sigma, b.sigma)


def test_a_dataset_whose_arrays_hold_a_nan_is_run_with_the_rows_skipped_and_counted():
    ds = vanav.simulate("exp2", seed=1).between(40.0, 50.0)
    imu = ds.imu.data.copy()
    imu[[10, 20], 4] = np.inf
    dvl = ds.dvl.data.copy()
    dvl[3, 1] = np.nan
    bad = dataclasses.replace(ds, imu=Table(ds.imu.columns, imu), dvl=Table(ds.dvl.columns, dvl))
    for backend in ("mekf", "fixed-lag", "batch"):
        with pytest.warns(DataWarning, match=r"imu: dropped 2 row\(s\) with NaN/Inf or empty values \(row 10, 20\)"):
            tr = vanav.run(bad, backend)
        assert np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.sigma)), backend
        assert len(tr.stats.input_faults) == 2 and "dvl: dropped 1 row(s)" in tr.stats.input_faults[1]


def test_save_over_an_existing_dataset_needs_overwrite_and_keeps_what_is_not_vanavs(tmp_path):
    ds = vanav.simulate("exp2", seed=1).between(40.0, 41.0)
    folder = ds.save(tmp_path / "m")
    with pytest.raises(InputError, match="exists; vanav does not overwrite it .*overwrite=True"):
        ds.save(folder)
    ds.save(folder, overwrite=True)
    (folder / "notes.txt").write_text("mine\n")
    with pytest.raises(InputError, match="holds 'notes.txt'"):
        ds.save(folder, overwrite=True)
    assert (folder / "notes.txt").read_text() == "mine\n"


@pytest.fixture(scope="module")
def exp2():
    return vanav.simulate("exp2", seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["mekf", "fixed-lag", "batch"])
def test_a_60_s_imu_gap_restarts_the_estimate_and_says_so(exp2, backend):
    # the IMU rows from 40 s to 100 s deleted, the aids kept: the MEKF stacked 2321 aids into one
    # update (heading error 24 deg, NEES 4.6e6), the fixed lag wrote NaN, the batch said "converged"
    gapped = dataclasses.replace(exp2, imu=exp2.imu.mask((exp2.imu.t < 40.0) | (exp2.imu.t >= 100.0)))
    with pytest.warns(DataWarning, match=r"t = 100.000 s after an IMU gap of 60.000 s .* restarted from the reference"):
        tr = vanav.run(gapped, backend)
    assert np.all(np.isfinite(tr.x)) and tr.stats.invalid_rows == 0
    assert set(tr.mode[(tr.t >= 100.0) & (tr.t <= 101.0)]) == {"restart"} and len(tr.stats.restarts) == 1
    r = vanav.evaluate(tr, exp2.truth)
    assert r.metrics["pos_rmse_m"] < 0.05 and np.max(np.abs(r.e_psi)) < 0.5
    assert r.metrics["nees_mean"] < 10.0  # 6 dof: about 6 when honest


def test_a_restart_without_a_reference_grows_the_uncertainty_by_the_gap(exp2):
    gapped = dataclasses.replace(exp2, imu=exp2.imu.mask((exp2.imu.t < 40.0) | (exp2.imu.t >= 100.0)), truth=None, rtk=None)
    with pytest.warns(DataWarning, match="restarted from the estimate before the gap, its uncertainty grown by the gap"):
        tr = vanav.run(gapped)
    i = int(np.searchsorted(tr.t, 100.0))
    assert np.all(tr.sigma[i, 0:2] > 3.75 * 60.0 * 0.9)  # the A50's speed limit times the gap
    r = vanav.evaluate(tr, exp2.truth)
    late = r.t > 110.0
    assert np.sqrt(np.mean(r.e_p[late] ** 2)) < 0.05


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["mekf", "fixed-lag", "batch"])
def test_a_bridged_gap_keeps_the_estimate_honest(exp2, backend):
    # 0.8 s without IMU (shorter than [imu] max_gap_s): bridged holding the last sample, with the
    # process noise of the motion it misses; NEES was 1953 for the MEKF without it
    gapped = dataclasses.replace(exp2, imu=exp2.imu.mask((exp2.imu.t < 60.0) | (exp2.imu.t >= 60.8)))
    # With the bundle poses: the batch on the tags' corners is NOT yet honest across a bridged gap
    # (measured: RMSE 7.6 -> 13.7 mm, NEES 7.8 -> 13.2; the corners just after the gap, predicted
    # through the held sample, are good to millimetres where that motion is known to centimetres)
    from vanav.graph import GraphConfig

    opts = {"config": GraphConfig.from_suite(exp2.suite, tag_factor="bundle-pose")} if backend != "mekf" else {}
    base = vanav.evaluate(vanav.run(exp2, backend, **opts), exp2.truth)
    tr = vanav.evaluate(vanav.run(gapped, backend, **opts), exp2.truth)
    assert tr.metrics["pos_rmse_m"] < 1.1 * base.metrics["pos_rmse_m"]
    assert tr.metrics["nees_mean"] < 1.1 * base.metrics["nees_mean"]


def test_one_imu_row_1e9_s_after_the_rest_is_left_out_not_estimated_for_ever(exp2):
    ds = exp2.between(40.0, 50.0)
    imu = np.vstack([ds.imu.data, ds.imu.data[-1:] + np.r_[1e9, np.zeros(6)]])
    far = dataclasses.replace(ds, imu=Table(ds.imu.columns, imu))
    for backend in ("mekf", "fixed-lag", "batch"):
        with pytest.warns(DataWarning, match=r"1 IMU sample\(s\) at t = 100000004\d.\d+ s between gaps .* not estimated"):
            tr = vanav.run(far, backend)
        assert tr.t[-1] < 51.0 and np.all(np.isfinite(tr.x))


@pytest.fixture(scope="module")
def long_mission_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("long") / "m"
    vanav.simulate("exp1-s3", seed=0, with_tags=True).save(folder)
    return folder


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.0, 0.3, 0.7])
def test_ctrl_c_of_a_batch_run_is_one_line_exit_130_and_leaves_no_output(long_mission_dir, tmp_path, delay_s):
    # SIGINT of `run --backend batch` was mostly clean, but once a traceback and rc -11, once
    # "ImportError: initialization failed"
    import signal
    import subprocess
    import sys
    import time

    vanav_bin = Path(sys.executable).parent / "vanav"
    m = _copy(long_mission_dir, tmp_path)
    proc = subprocess.Popen([str(vanav_bin), "run", str(m), "--backend", "batch", "-o", str(tmp_path / "out")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    started = time.monotonic()
    line = ""
    while "running batch" not in line and time.monotonic() - started < 60.0:  # bounded: the run starts
        line = proc.stderr.readline()
        if not line and proc.poll() is not None:
            break
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:  # finished before the signal came: nothing to check
        pytest.skip("the run ended before the interrupt")
    assert proc.returncode == 130, err
    assert "vanav: interrupted" in err and "Traceback" not in err, err
    assert not (tmp_path / "out" / "trajectory.csv").exists() or \
        vanav.load_trajectory(tmp_path / "out").t.size > 0  # complete or absent, never half
    assert not list((tmp_path / "out").glob("*.part")) if (tmp_path / "out").exists() else True


def test_an_unreachable_scheduler_is_one_line_not_a_wait(tmp_path, capsys, monkeypatch):
    import socket

    import vanav.sweep

    with socket.socket() as s:  # a port on this machine that nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(vanav.sweep, "SCHEDULER_TIMEOUT_S", 2.0)
    rc = main(["sweep", "montecarlo", "exp2", "--runs", "2", "--t-end", "3", "--scheduler", f"tcp://127.0.0.1:{port}",
               "-o", str(tmp_path / "mc"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and re.search(rf"--scheduler tcp://127.0.0.1:{port}: no Dask scheduler answered within 2 s", err), err


def test_saving_a_trajectory_over_a_file_of_mine_is_refused(tmp_path):
    tr = vanav.run(vanav.simulate("exp2", seed=1).between(40.0, 42.0))
    (tmp_path / "trajectory.csv").write_text("my precious notes\n")
    with pytest.raises(InputError, match="trajectory.csv: exists and is not a vanav output"):
        tr.save(tmp_path)
    assert (tmp_path / "trajectory.csv").read_text() == "my precious notes\n"
    tr.save(tmp_path / "fresh")
    tr.save(tmp_path / "fresh")  # its own output, replaced
