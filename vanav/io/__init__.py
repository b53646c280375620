"""Readers and writers: dataset directories (CSV streams), ROS bags, atomic output.

Readers turn files into the stream model of :mod:`vanav.streams` (tables, faults) plus what the
file says of its suite and clock; :mod:`vanav.dataset` assembles the :class:`~vanav.dataset.Dataset`.
The bag modules (:mod:`vanav.io.bag`) load rosbags on first use.
"""

from __future__ import annotations

from pathlib import Path

from vanav.io.atomic import atomic_write
from vanav.io.csvstream import read_stream, write_stream

__all__ = ["atomic_write", "read_stream", "write_stream", "is_bag", "BAG_SUFFIXES"]

BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def is_bag(path: str | Path) -> bool:
    """True for a ROS1 ``.bag``, a ROS2 ``.mcap``/``.db3`` file or a ROS2 bag folder."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").exists() and not (path / "imu.csv").exists()
    return path.suffix.lower() in BAG_SUFFIXES
