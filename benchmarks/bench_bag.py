"""Benchmark: reading a 3-minute mission bag (IMU 250 Hz, DVL, tag poses, RTK INS; no images).

Writes exp1-s3 with its tag poses (180 s) in each format, then prints the median load time of
vanav.load against rosbags' own deserialization of every message (the baseline, same process).

    python benchmarks/bench_bag.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import tempfile
import warnings
from pathlib import Path

import vanav
from _timing import median_time
from vanav.io.bag import write_bag
from vanav.io.rostypes import typestore



def deserialize_all(path, ros):
    from rosbags.highlevel import AnyReader

    with AnyReader([path], default_typestore=typestore(ros)) as r:
        for conn, _, raw in r.messages():
            r.deserialize(raw, conn.msgtype)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    ds = vanav.simulate("exp1-s3", seed=0, with_tags=True)
    warnings.simplefilter("ignore")
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("bag1", "bag2", "mcap"):
            path = write_bag(ds, Path(tmp) / f"m_{fmt}", fmt)
            size = sum(f.stat().st_size for f in ([path] if path.is_file() else path.iterdir())) / 1e6
            t_base = median_time(lambda: deserialize_all(path, 1 if fmt == "bag1" else 2), max(1, args.repeat // 2))
            t_load = median_time(lambda: vanav.load(path, suite=ds.suite), args.repeat)
            print(f"{fmt:5s} {size:5.1f} MB, {ds.duration:.0f} s: vanav.load median {t_load:.3f} s; "
                  f"rosbags deserializing every message {t_base:.3f} s; ratio {t_base / t_load:.1f}x")


if __name__ == "__main__":
    main()
