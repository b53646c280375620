"""Benchmark: simulating a mission and loading a dataset directory.

Prints medians of several runs, each as a ratio against a baseline run in the same process:
* simulate("exp1-s3") (180 s) in times real time;
* vanav.load(dir) of that mission against a bare ``numpy.loadtxt`` of the same CSV files
  (the cost of validation and error reporting on top of parsing).

    python benchmarks/bench_io.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import vanav
from _timing import median_time



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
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


if __name__ == "__main__":
    main()
