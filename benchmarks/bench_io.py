"""Benchmark: simulating a mission and loading a dataset directory.

Prints medians of several runs, each as a ratio against a baseline run in the same process:
* simulate("exp1-s3") (180 s) in times real time;
* vanav.load(dir) of that mission against a bare ``numpy.loadtxt`` of the same CSV files
  (the cost of validation and error reporting on top of parsing);
* memory: a 1-million-row ``imu.csv`` (about 140 MB) loaded, run through the MEKF and written
  out, each in a fresh process, as the peak resident memory beyond the imports, in multiples of
  the file's size (the bound: 4x).

    python benchmarks/bench_io.py [--repeat 5] [--rows 1000000]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

import vanav
from _timing import median_time

#: run in a fresh process: the peak resident memory of one step beyond what the imports take
_PROBE = """
import sys, warnings
warnings.simplefilter("ignore")
import numpy as np, vanav, vanav.filters
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) / 1e3  # kB -> MB
vanav.run(vanav.simulate("exp2", seed=0).between(40.0, 41.0))  # compiled kernels loaded
with open("/proc/self/clear_refs", "w") as fh:
    fh.write("5")  # the peak resident memory (VmHWM) starts again from here
base = status("VmRSS")
ds = vanav.load(sys.argv[1])
if sys.argv[2] != "load":
    tr = vanav.run(ds)
    if sys.argv[2] == "save":
        tr.save(sys.argv[3])
print(status("VmHWM") - base)
"""


def _big_imu(folder: Path, rows: int) -> Path:
    """A still vehicle's IMU for ``rows`` samples at 250 Hz, with an [initial_state]."""
    rng = np.random.default_rng(0)
    t = np.arange(rows) * 0.004
    f = rng.normal(0.0, 0.02, (rows, 3)) + [0.0, 0.0, -9.82]
    w = rng.normal(0.0, 0.001, (rows, 3))
    ds = vanav.Dataset(suite=vanav.default_suite().replace(initial_state=vanav.suite.InitialStateConfig(
        p_n_m=(0.0, 0.0, 0.0), v_n_m_s=(0.0, 0.0, 0.0), rpy_deg=(0.0, 0.0, 0.0))),
        imu=vanav.streams.Table(("t", "ax", "ay", "az", "wx", "wy", "wz"), np.column_stack([t, f, w])))
    return ds.save(folder / "big")


def memory(rows: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = _big_imu(Path(tmp), rows)
        mb = (folder / "imu.csv").stat().st_size / 1e6
        print(f"memory of a {rows}-row imu.csv ({mb:.0f} MB), peak resident beyond the imports, fresh process each:")
        for step in ("load", "run", "save"):
            out = subprocess.run([sys.executable, "-c", _PROBE, str(folder), step, str(Path(tmp) / "out")],
                                 capture_output=True, text=True, check=True)
            peak = float(out.stdout.strip().splitlines()[-1])
            what = {"load": "vanav.load", "run": "vanav.load + vanav.run (MEKF)", "save": "load + run + Trajectory.save"}[step]
            print(f"  {what:32s} {peak:7.0f} MB = {peak / mb:.2f}x the file")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rows", type=int, default=1_000_000)
    args = ap.parse_args()

    t_sim = median_time(lambda: vanav.simulate("exp1-s3", seed=0), args.repeat)
    ds = vanav.simulate("exp1-s3", seed=0)
    print(f"simulate exp1-s3 ({ds.duration:.0f} s, {len(ds.imu)} IMU samples): median {t_sim:.3f} s "
          f"= {ds.duration / t_sim:.0f}x real time")

    with tempfile.TemporaryDirectory() as tmp:
        folder = ds.save(Path(tmp) / "s3")
        files = sorted(folder.glob("*.csv"))
        t_base = median_time(lambda: [np.loadtxt(f, delimiter=",", skiprows=1) for f in files], args.repeat)
        t_load = median_time(lambda: vanav.load(folder), args.repeat)
        mb = sum(f.stat().st_size for f in files) / 1e6
        t_save = median_time(lambda: ds.save(Path(tmp) / "again", overwrite=True), args.repeat)
    print(f"numpy.loadtxt of the {len(files)} CSV files ({mb:.1f} MB): median {t_base:.3f} s (baseline)")
    print(f"vanav.load with validation:                 median {t_load:.3f} s = {t_load / t_base:.2f}x the baseline")
    print(f"Dataset.save (exact floats, atomic):        median {t_save:.3f} s = {t_save / t_base:.2f}x the baseline")
    memory(args.rows)


if __name__ == "__main__":
    main()
