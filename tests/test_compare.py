"""Backend comparison, metrics against hand-computed cases, chi-square bounds against SciPy,
and the Dask sweeps against serial runs."""

from __future__ import annotations

import csv
import math
import re
import warnings

import numpy as np
import pytest
from scipy import stats as sps

import vanav
from vanav.cli import main
from vanav.compare import compare, nis_summary
from vanav.runstats import NisSeries, RunStats, StreamCounts
from vanav.geometry import euler_to_quat
from vanav.streams import Table
from vanav.stats import chi2_cdf, chi2_ppf, nees_band
from vanav.sweep import MissionSpec, montecarlo, tune
from vanav.trajectory import Trajectory

TRUTH_COLS = ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz")


def _truth(t, p, v, yaw):
    q = np.array([euler_to_quat(0.0, 0.0, y) for y in yaw])
    return Table(TRUTH_COLS, np.column_stack([t, p, v, q]))


def _traj(t, p, v, yaw, cov=None):
    q = np.array([euler_to_quat(0.0, 0.0, y) for y in yaw])
    x = np.column_stack([p, v, np.zeros((t.size, 3)), q, np.zeros((t.size, 3))])
    cov = np.tile(np.eye(6) * 0.01, (t.size, 1, 1)) if cov is None else cov
    sig = np.sqrt(np.column_stack([np.einsum("nii->ni", cov[:, :3, :3]), np.full((t.size, 3), 0.01),
                                   np.einsum("nii->ni", cov[:, 3:, 3:])]))
    return Trajectory(t, x, sig, np.full(t.size, "ins"), "test", cov)


def test_rmse_percentile_and_max_match_hand_computed_values():
    t = np.arange(0.0, 10.0, 0.1)
    zero = np.zeros((t.size, 3))
    off = np.column_stack([0.3 * np.ones(t.size), 0.4 * np.ones(t.size), np.zeros(t.size)])  # e_p = 0.5 m
    r = vanav.evaluate(_traj(t, zero, zero, np.zeros(t.size)), _truth(t, off, zero, np.radians(np.full(t.size, 2.0))))
    m = r.metrics
    assert m["pos_rmse_m"] == pytest.approx(0.5, abs=1e-12) and m["pos_max_m"] == pytest.approx(0.5, abs=1e-12)
    assert m["pos_p95_m"] == pytest.approx(0.5, abs=1e-12) and m["yaw_rmse_deg"] == pytest.approx(2.0, abs=1e-9)
    # a ramp: e_p = 0, 0.01, ..., 0.99 -> RMSE sqrt(mean(k^2)) / 100, p95 by linear interpolation
    ramp = np.column_stack([np.arange(t.size) / 100.0, np.zeros(t.size), np.zeros(t.size)])
    m = vanav.evaluate(_traj(t, zero, zero, np.zeros(t.size)), _truth(t, ramp, zero, np.zeros(t.size))).metrics
    k = np.arange(100)
    assert m["pos_rmse_m"] == pytest.approx(math.sqrt(np.sum(k**2) / 100) / 100, rel=1e-12)
    assert m["pos_p95_m"] == pytest.approx((94 + 0.05) / 100, rel=1e-12)  # rank 0.95 * 99 = 94.05
    assert m["pos_max_m"] == pytest.approx(0.99) and m["dnv_1m_95"]


def test_nees_of_a_known_gaussian_sample_lies_in_its_band():
    rng = np.random.default_rng(7)
    n = 400
    t = np.arange(n) * 1.0
    A = rng.normal(size=(6, 6))
    C = A @ A.T * 0.01 + np.eye(6) * 0.001
    e = rng.multivariate_normal(np.zeros(6), C, n)
    # truth = estimate + error: position error e[:, :3]; attitude error as a small rotation about z only
    # is not general, so put the whole error on position and keep the attitude exact with a 3-dof check
    zero = np.zeros((n, 3))
    Cp = C[:3, :3]
    cov = np.tile(np.eye(6), (n, 1, 1))
    cov[:, :3, :3] = Cp
    cov[:, 3:, 3:] = np.eye(3) * 1e-6
    r = vanav.evaluate(_traj(t, zero, zero, np.zeros(n), cov), _truth(t, e[:, :3], zero, np.zeros(n)), dof=6)
    lo, hi = nees_band(3, n)
    assert lo < r.metrics["nees_mean"] < hi
    # and an overconfident covariance (errors twice the sigma) is outside it
    r2 = vanav.evaluate(_traj(t, zero, zero, np.zeros(n), cov / 4.0), _truth(t, e[:, :3], zero, np.zeros(n)))
    assert r2.metrics["nees_mean"] > hi


@pytest.mark.parametrize("dof", [1, 3, 6, 60, 600])
def test_nees_band_is_the_chi_square_of_all_runs(dof):
    lo, hi = nees_band(dof, 10)
    assert lo == pytest.approx(sps.chi2.ppf(0.025, 10 * dof) / 10, rel=1e-9)
    assert hi == pytest.approx(sps.chi2.ppf(0.975, 10 * dof) / 10, rel=1e-9)


def test_chi_square_two_dof_is_exponential():
    # analytic: chi2(2) is exponential with mean 2, cdf 1 - exp(-x/2), quantile -2 ln(1 - p)
    for p in (0.025, 0.5, 0.95, 0.999):
        assert chi2_ppf(p, 2) == pytest.approx(-2.0 * np.log1p(-p), rel=1e-12)
        assert chi2_cdf(-2.0 * np.log1p(-p), 2) == pytest.approx(p, rel=1e-12)
    with pytest.raises(ValueError):
        chi2_ppf(1.0, 3)


def test_nis_summary_and_rejection_counts():
    nis = {"dvl": NisSeries(np.arange(4.0), np.array([0.1, 3.0, 50.0, np.nan]), np.ones(4, bool), 3)}
    mean, share, n = nis_summary(nis)["dvl"]
    assert n == 3 and mean == pytest.approx((0.1 + 3.0 + 50.0) / 3)
    assert share == pytest.approx(1 / 3)  # 0.1 is below chi2(3) 2.5 % (0.216), 50 above 97.5 %
    rej = RunStats(streams={"dvl": StreamCounts(10, {"no_bottom_lock": 2, "over_speed": 1}),
                            "tags": StreamCounts(5, {"too_far": 1})}, gated={"dvl": 3, "tag_heading": 1}).rejections()
    assert rej == {"dvl": {"total": 10, "no_bottom_lock": 2, "over_speed": 1, "gated": 3},
                   "tags": {"total": 5, "too_far": 1, "gated": 1}}


@pytest.fixture(scope="module")
def short_comparison():
    ds = vanav.simulate("exp2", seed=3).between(30.0, 70.0)
    return ds, compare(ds)


@pytest.mark.slow
def test_compare_runs_every_backend_and_tabulates_them(short_comparison, tmp_path):
    ds, cmp = short_comparison
    assert list(cmp.results) == ["mekf", "fixed-lag", "batch"]
    for name, res in cmp.results.items():
        m = vanav.evaluate(res.traj, ds.truth).metrics
        assert res.row["pos_rmse_m"] == pytest.approx(m["pos_rmse_m"], rel=1e-12)
        assert res.row["rejected_tags"] == sum(v for k, v in res.traj.stats.rejections()["tags"].items() if k != "total")
        assert res.row["x_real_time"] == pytest.approx(ds.duration / res.run_time_s)
    # the batch's cost includes the MEKF run that starts it
    assert cmp.results["batch"].run_time_s > cmp.results["mekf"].run_time_s
    assert cmp.results["batch"].row["pos_rmse_m"] < cmp.results["mekf"].row["pos_rmse_m"]
    report = cmp.write(tmp_path)
    rows = list(csv.DictReader(open(tmp_path / "comparison.csv")))
    assert [r["backend"] for r in rows] == ["mekf", "fixed-lag", "batch"]
    assert float(rows[2]["pos_rmse_m"]) == cmp.results["batch"].row["pos_rmse_m"]
    md = (tmp_path / "comparison.md").read_text()
    assert sum(ln.startswith("| ") for ln in md.splitlines()) == 4 and "NIS per sensor" in md
    for f in ("errors.png", "track.png", "dvl.png"):
        assert (tmp_path / f).read_bytes()[:4] == b"\x89PNG"
        assert f in report.read_text() and f in (tmp_path / "report.html").read_text()
    assert vanav.load_trajectory(tmp_path / "fixed-lag" / "smoothed").backend == "smoothed"


def test_compare_needs_a_reference_and_known_backends():
    ds = vanav.simulate("exp2", seed=0).between(40.0, 45.0)
    with pytest.raises(vanav.InputError, match="unknown backend"):
        compare(ds, ("mekf", "ukf"))
    import dataclasses

    with pytest.raises(vanav.InputError, match="nothing to compare against"):
        compare(dataclasses.replace(ds, truth=None, rtk=None), ("mekf",))


@pytest.mark.slow
def test_a_dask_sweep_gives_the_serial_numbers(capfd):
    serial = montecarlo("exp2", 2, ("mekf", "batch"), t_end=50.0, scheduler="serial")
    dask = montecarlo("exp2", 2, ("mekf", "batch"), t_end=50.0, workers=2)
    err = capfd.readouterr().err
    assert re.search(r"dask dashboard: http://127\.0\.0\.1:\d+/status", err), err  # its address, on a free port
    assert "already in use" not in err
    for b in ("mekf", "batch"):
        for m in ("pos_rmse_m", "nees_mean", "yaw_rmse_deg"):
            np.testing.assert_array_equal(serial.metric(b, m), dask.metric(b, m))
        np.testing.assert_array_equal(serial.anees(b), dask.anees(b))
    rows = {r["backend"]: r for r in serial.summary_rows()}
    assert rows["batch"]["rmse_mean_m"] < rows["mekf"]["rmse_mean_m"]
    assert serial.band == pytest.approx(nees_band(6, 2))


@pytest.mark.slow
def test_tuning_lowers_the_rmse_and_writes_a_loadable_suite(tmp_path):
    missions = [MissionSpec("exp2", 0, t_end=60.0)]
    check = [MissionSpec("exp2", 1, t_end=60.0), MissionSpec("exp2", 2, t_end=60.0)]
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = tune(missions, check, params=("dvl",), scales=(0.5, 1.0, 4.0), rounds=1, scheduler="serial")
    tried = [v["dvl"] for v, _, _ in res.history]
    on_edge = res.best["dvl"] in (min(tried), max(tried))
    assert ("dvl" in res.edges) == on_edge
    assert any("value tried" in str(w.message) and "optimum may lie beyond" in str(w.message) for w in rec) == on_edge
    start_rmse = next(r for v, r, n in res.history if v == res.start)
    assert res.best_rmse <= start_rmse and len(res.history) == 3
    assert set(res.check) == {"exp2:1", "exp2:2"}
    path = res.write(tmp_path)
    suite = vanav.load_suite(path)
    assert suite.dvl.sigma_m_s == pytest.approx(res.best["dvl"])
    assert (tmp_path / "tune.csv").read_text().count("\n") == 4


@pytest.mark.slow
def test_compare_and_sweep_from_the_command_line(tmp_path, capsys):
    ds = vanav.simulate("exp2", seed=1).between(40.0, 55.0)
    ds.save(tmp_path / "m")
    assert main(["compare", str(tmp_path / "m"), "--backends", "mekf,batch", "-o", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "mekf" in out and "batch" in out and (tmp_path / "c" / "report.html").exists()
    assert main(["compare", str(tmp_path / "m"), "--backends", "mekf,ekf", "-o", str(tmp_path / "c2")]) == 2
    assert main(["sweep", "montecarlo", "exp2", "--runs", "1", "-o", str(tmp_path / "mc")]) == 2
    assert "at least 2" in capsys.readouterr().err
    assert main(["sweep", "montecarlo", "exp2", "--runs", "2", "--t-end", "45", "--backends", "mekf", "--serial", "-q",
                 "-o", str(tmp_path / "mc")]) == 0
    assert (tmp_path / "mc" / "montecarlo.csv").read_text().count("\n") == 3
    assert (tmp_path / "mc" / "anees.png").stat().st_size > 1000
