"""The dataset directory: exact round trip, and each bad input with its one-line error."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import vanav
from vanav.cli import main
from vanav.errors import DataWarning, InputError
from vanav.io import atomic_write
from vanav.streams import Table


@pytest.fixture
def small(tmp_path, sim):
    """A 20 s slice of exp2 written as a dataset directory."""
    ds = sim("exp2").between(40.0, 60.0)
    return ds, ds.save(tmp_path / "mission")


def _csv(folder, name):
    return (folder / name).read_text().splitlines()


def _put(folder, name, lines):
    (folder / name).write_text("\n".join(lines) + "\n")


def test_round_trip_is_exact(small):
    ds, folder = small
    back = vanav.load(folder)
    assert back.equals(ds)
    assert back.t0_ns == ds.t0_ns == vanav.sim.T0_NS
    assert set(back.streams()) == {"imu", "dvl", "tag_pose", "tag_detections", "gnss", "truth", "rtk"}
    assert back.faults == [] and back.imu_gaps == []


def test_saving_twice_removes_streams_the_new_dataset_lacks(small):
    ds, folder = small
    ds.without("tag_pose").save(folder, overwrite=True)
    assert not (folder / "tag_pose.csv").exists()
    assert vanav.load(folder).tag_pose is None


def test_unknown_extra_columns_are_ignored(small):
    ds, folder = small
    lines = _csv(folder, "imu.csv")
    _put(folder, "imu.csv", [lines[0] + ",temperature"] + [ln + ",25.0" for ln in lines[1:]])
    assert vanav.load(folder).imu.equals(ds.imu)


def _error(folder):
    with pytest.raises(InputError) as err:
        vanav.load(folder)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_missing_required_file(small):
    _, folder = small
    (folder / "imu.csv").unlink()
    assert "imu.csv: missing file" in _error(folder)


def test_missing_column_names_file_and_column(small):
    _, folder = small
    lines = _csv(folder, "dvl.csv")
    _put(folder, "dvl.csv", [ln.rsplit(",", 3)[0] + "," + ",".join(ln.split(",")[5:]) for ln in lines])
    assert "dvl.csv: missing column 'valid'" in _error(folder)


def test_text_that_is_not_a_number_names_line_and_column(small):
    _, folder = small
    lines = _csv(folder, "imu.csv")
    cells = lines[7].split(",")
    cells[3] = "abc"
    lines[7] = ",".join(cells)
    _put(folder, "imu.csv", lines)
    assert "imu.csv: line 8, column 'az': 'abc' is not a number" in _error(folder)


def test_timestamps_going_backwards_are_fatal(small):
    _, folder = small
    lines = _csv(folder, "imu.csv")
    lines[10], lines[11] = lines[11], lines[10]
    _put(folder, "imu.csv", lines)
    msg = _error(folder)
    assert "imu.csv: line 12, column 't'" in msg and "goes backwards" in msg


def test_repeated_timestamps_are_fatal(small):
    _, folder = small
    lines = _csv(folder, "dvl.csv")
    lines.insert(5, lines[4])
    _put(folder, "dvl.csv", lines)
    msg = _error(folder)
    assert "dvl.csv: line 6" in msg and "repeats" in msg


def test_empty_stream_is_fatal(small):
    _, folder = small
    _put(folder, "gnss.csv", _csv(folder, "gnss.csv")[:1])
    assert "gnss.csv: no data rows" in _error(folder)


def test_empty_file_is_fatal(small):
    _, folder = small
    (folder / "tag_pose.csv").write_text("")
    assert "tag_pose.csv: empty file" in _error(folder)


def test_truncated_row_is_fatal(small):
    _, folder = small
    lines = _csv(folder, "imu.csv")
    lines[-1] = lines[-1][: len(lines[-1]) // 2]
    _put(folder, "imu.csv", lines)
    assert f"imu.csv: line {len(lines)}:" in _error(folder)


def test_bad_suite_key_is_fatal(small):
    _, folder = small
    text = (folder / "suite.toml").read_text().replace("t_acc_s = 1000.0", 't_acc_s = "long"')
    (folder / "suite.toml").write_text(text)
    assert "[imu] t_acc_s: expected a number" in _error(folder)


def test_nan_and_inf_rows_are_dropped_counted_and_named(small):
    ds, folder = small
    lines = _csv(folder, "imu.csv")
    for i, bad in ((5, "nan"), (9, "inf"), (20, "")):
        cells = lines[i].split(",")
        cells[2] = bad
        lines[i] = ",".join(cells)
    _put(folder, "imu.csv", lines)
    with pytest.warns(DataWarning, match=r"imu.csv: dropped 3 row\(s\) with NaN/Inf or empty values \(line 6, 10, 21\)"):
        back = vanav.load(folder)
    assert len(back.imu) == len(ds.imu) - 3
    assert back.faults[0].lines == (6, 10, 21)


def test_quaternion_far_from_unit_is_dropped(small):
    _, folder = small
    lines = _csv(folder, "tag_pose.csv")
    cells = lines[3].split(",")
    cells[4] = "2.0"  # qw
    lines[3] = ",".join(cells)
    _put(folder, "tag_pose.csv", lines)
    with pytest.warns(DataWarning, match="tag_pose.csv: dropped 1 row.*quaternion norm.*line 4"):
        vanav.load(folder)


def test_out_of_range_values_are_dropped(small):
    _, folder = small
    lines = _csv(folder, "imu.csv")
    cells = lines[30].split(",")
    cells[5] = "50.0"  # 2900 deg/s: beyond the ADIS16490's 100 deg/s
    lines[30] = ",".join(cells)
    _put(folder, "imu.csv", lines)
    lines = _csv(folder, "dvl.csv")
    cells = lines[2].split(",")
    cells[4] = "3"  # valid must be 0 or 1
    lines[2] = ",".join(cells)
    _put(folder, "dvl.csv", lines)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DataWarning)
        back = vanav.load(folder)
    msgs = [str(w.message) for w in caught]
    assert any("imu.csv: dropped 1 row(s) with angular rate beyond the sensor range" in m and "line 31" in m for m in msgs)
    assert any("dvl.csv: dropped 1 row(s) with 'valid' not 0 or 1 (line 3)" in m for m in msgs)
    assert len(back.faults) == 2


def test_imu_gaps_are_reported_not_fatal(small):
    ds, folder = small
    lines = _csv(folder, "imu.csv")
    del lines[100:200]  # 0.4 s without IMU
    _put(folder, "imu.csv", lines)
    with pytest.warns(DataWarning, match=r"imu.csv: 1 gap\(s\) longer than 0.020 s \(largest 0.40"):
        back = vanav.load(folder)
    assert len(back.imu_gaps) == 1 and back.imu_gaps[0].duration == pytest.approx(0.4, abs=0.01)


def test_missing_suite_falls_back_to_the_paper_suite_with_a_warning(small):
    _, folder = small
    (folder / "suite.toml").unlink()
    with pytest.warns(DataWarning, match="no suite.toml"):
        back = vanav.load(folder)
    assert back.suite.tags.psi_off_deg == 228.5


def test_not_a_dataset():
    with pytest.raises(InputError, match="no such file or directory"):
        vanav.load("/nonexistent/mission")


def test_cli_bad_input_exits_2_with_one_line(small, capsys):
    _, folder = small
    lines = _csv(folder, "imu.csv")
    lines[3] = lines[3].replace(",", ",x", 1)
    _put(folder, "imu.csv", lines)
    assert main(["info", str(folder)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "imu.csv: line 4, column 't'" not in err[0] and "imu.csv: line 4, column 'ax'" in err[0]


def test_atomic_write_leaves_nothing_when_interrupted(tmp_path):
    target = tmp_path / "out.csv"
    with pytest.raises(RuntimeError):
        with atomic_write(target) as fh:
            fh.write("t,x\n1,")
            raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_interrupted_dataset_save_leaves_no_directory(tmp_path, sim, monkeypatch):
    import vanav.dataset as dsmod

    ds = sim("exp2").between(0.0, 2.0)

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(dsmod, "save_suite", boom)
    with pytest.raises(KeyboardInterrupt):
        ds.save(tmp_path / "m")
    assert list(tmp_path.iterdir()) == []


def test_between_and_without():
    t = np.arange(10.0)
    tab = Table(("t", "x"), np.column_stack([t, t * 2]))
    assert tab.between(2.0, 5.0).t.tolist() == [2.0, 3.0, 4.0]
    with pytest.raises(ValueError):
        Table(("x", "t"), np.zeros((1, 2)))


def test_corners_of_several_cameras_must_say_which_camera(tmp_path):
    import dataclasses

    from vanav.streams import Table

    ds = vanav.simulate("harbor-tour", seed=0).between(0.0, 30.0)
    td = ds.tag_detections
    keep = [c for c in td.columns if c != "camera"]
    no_cam = dataclasses.replace(ds, tag_detections=Table(keep, td[keep]))
    with pytest.raises(vanav.errors.InputError, match=r"tag_detections: no 'camera' column, but the suite has 2 cameras"):
        vanav.run(no_cam, "batch")
