"""Files in and out: dataset directories (CSV + suite.toml) and atomic output."""

from __future__ import annotations

from pathlib import Path

from vanav.io.atomic import atomic_write
from vanav.io.table import STREAMS, TAG_COV_COLUMNS, Fault, StreamSpec, Table, read_stream, write_stream

__all__ = ["atomic_write", "STREAMS", "TAG_COV_COLUMNS", "Fault", "StreamSpec", "Table", "read_stream", "write_stream", "is_bag"]

BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def is_bag(path: str | Path) -> bool:
    """True for a ROS1 ``.bag``, a ROS2 ``.mcap``/``.db3`` file or a ROS2 bag folder."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").exists() and not (path / "imu.csv").exists()
    return path.suffix.lower() in BAG_SUFFIXES
