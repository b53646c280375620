"""vanav calibrate-tags: a bundle of deliberately irregular tags (centres off by centimetres, each
turned by degrees) rendered from many viewpoints; the bundle adjustment must recover each tag's
pose to millimetres and tenths of a degree, with an honest uncertainty, and the calibrated layout
must make vanav detect's poses better than the nominal one."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import cv2
import numpy as np
import pytest

import vanav
from vanav.cli import main
from vanav.geometry import euler_to_rot, so3_exp, so3_log
from vanav.sim.render import FrameRenderer
from vanav.suite import suite_from_dict
from vanav.vision.frontend import detect_poses

TRUE = {0: (0.0, 0.0, 0.0), 1: (1.013, 0.021, 0.012), 2: (2.034, -0.018, -0.025), 3: (0.021, -0.95, 0.03),
        4: (1.07, -1.02, -0.04)}
TURNED = {1: (1.5, -2.0, 3.0), 2: (-2.5, 1.0, -1.5), 3: (0.8, 2.2, 0.5), 4: (-1.2, -1.8, 2.5)}
NOMINAL = {0: (0.0, 0.0, 0.0), 1: (1.0, 0.0, 0.0), 2: (2.0, 0.0, 0.0), 3: (0.0, -1.0, 0.0), 4: (1.0, -1.0, 0.0)}


def _suite(layout, orientation=None):
    base = vanav.default_suite()
    cam = dataclasses.replace(base.camera, image_size=(1280, 960), fx=900.0, fy=900.0, cx=640.0, cy=480.0,
                              distortion=(-0.05, 0.01, 0.0, 0.0, 0.0))
    return base.replace(camera=cam, tags=dataclasses.replace(base.tags, layout=layout, orientation=orientation or {},
                                                             size_m=0.3))


def _views(rng, n):
    for _ in range(n):
        d = rng.uniform(2.5, 6.0)
        R = so3_exp(np.radians(rng.normal(0.0, [8.0, 20.0, 5.0])))
        yield R, np.array([1.0 + rng.normal(0, 0.6), -0.5 + rng.normal(0, 0.3), -d])


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cal")
    truth = _suite(TRUE, TURNED)
    r = FrameRenderer(truth, seed=1)
    folder = tmp / "frames"
    folder.mkdir()
    rows = []
    for k, (R, t) in enumerate(_views(np.random.default_rng(0), 60)):
        cv2.imwrite(str(folder / f"f{k:03d}.png"), r.render(R, t))
        rows.append(f"{k * 0.1!r},f{k:03d}.png")
    (folder / "broken.png").write_bytes(b"not a png")  # a corrupt frame: counted, skipped
    rows.append("6.5,broken.png")
    (folder / "index.csv").write_text("t,file\n" + "\n".join(rows) + "\n")
    vanav.save_suite(_suite(NOMINAL), tmp / "s.toml")  # the user knows the camera and the nominal layout
    return tmp, folder


def test_the_bundle_adjustment_recovers_each_tag_to_millimetres_and_tenths_of_a_degree(calibrated, capsys):
    tmp, folder = calibrated
    out = tmp / "bundle.toml"
    assert main(["calibrate-tags", str(folder), "--suite", str(tmp / "s.toml"), "--reference", "0", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "1 unreadable frame" in printed and f"wrote {out}" in printed
    tags = suite_from_dict(tomllib.loads(out.read_text()), str(out)).tags  # the suite reads what it writes
    assert set(tags.layout) == set(TRUE)
    text = out.read_text()
    z = []
    for i, c in TRUE.items():
        e = np.array(tags.layout[i]) - np.array(c)
        assert np.max(np.abs(e)) <= 0.005, (i, e)
        R_true = euler_to_rot(*np.radians(TURNED.get(i, (0.0, 0.0, 0.0))))
        R_est = euler_to_rot(*np.radians(tags.orientation.get(i, (0.0, 0.0, 0.0))))
        assert math.degrees(np.linalg.norm(so3_log(R_true.T @ R_est))) <= 0.2, i
        if i:  # each error against its stated 1-sigma (from the file's comment)
            line = next(ln for ln in text.splitlines() if ln.startswith(f'"{i}"'))
            mm = [float(v) for v in line.split("1-sigma ")[1].split(" mm")[0].split(",")]
            z += list(1e3 * e / np.array(mm))
    z = np.array(z)
    assert np.all(np.abs(z) < 3.5) and 0.1 < np.sqrt(np.mean(z**2)) < 1.5, z  # honest, not hugely conservative


def test_the_calibrated_layout_makes_detected_poses_better(calibrated):
    tmp, folder = calibrated
    out = tmp / "bundle.toml"
    if not out.exists():
        assert main(["calibrate-tags", str(folder), "--suite", str(tmp / "s.toml"), "-o", str(out), "-q"]) == 0
    cal = suite_from_dict(tomllib.loads(out.read_text())).tags
    truth = _suite(TRUE, TURNED)
    r = FrameRenderer(truth, seed=9)
    views = list(_views(np.random.default_rng(5), 12))
    frames = [(float(k), r.render(R, t), str(k)) for k, (R, t) in enumerate(views)]
    err = {}
    for name, tags in (("nominal", _suite(NOMINAL).tags), ("calibrated", dataclasses.replace(_suite(NOMINAL).tags,
                                                                                             layout=cal.layout,
                                                                                             orientation=cal.orientation))):
        table, _ = detect_poses(frames, _suite(NOMINAL).replace(tags=tags))
        assert len(table) >= len(views) - 2
        err[name] = np.median([np.linalg.norm(row[1:4] - views[int(row[0])][1]) for row in table.data])
    assert err["calibrated"] < 0.1 * err["nominal"] and err["calibrated"] < 0.02, err  # at 2.5-6 m


def test_calibrate_tags_bad_input_is_one_line(calibrated, tmp_path, capsys):
    tmp, folder = calibrated
    mine = tmp_path / "mine.toml"
    mine.write_text("mine\n")
    assert main(["calibrate-tags", str(folder), "--suite", str(tmp / "s.toml"), "-o", str(mine)]) == 2
    assert mine.read_text() == "mine\n" and "exists and is not a bundle file vanav wrote" in capsys.readouterr().err
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(3):
        cv2.imwrite(str(blank / f"b{k}.png"), np.full((480, 640), 128, np.uint8))
    (blank / "index.csv").write_text("t,file\n" + "".join(f"{k}.0,b{k}.png\n" for k in range(3)))
    assert main(["calibrate-tags", str(blank), "--suite", str(tmp / "s.toml"), "-o", str(tmp_path / "b.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "0 of 3 frames see two tags or more" in err[0]
    assert not (tmp_path / "b.toml").exists()
    assert main(["calibrate-tags", str(folder), "--suite", str(tmp / "s.toml"), "--reference", "77",
                 "-o", str(tmp_path / "c.toml")]) == 2
    assert "the reference tag 77 is in none of the frames" in capsys.readouterr().err
