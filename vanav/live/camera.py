"""The camera on the vehicle: frames from OpenCV ``VideoCapture`` (a device index, a file, an RTSP
URL or a GStreamer pipeline) or from a folder that frames are written into, detected and turned
into bundle poses in a worker process of its own, so that the IMU loop never waits for an image.

Each pose carries its exposure time: a folder's frame by the time in its file name (seconds, or
epoch nanoseconds, as ``vanav detect`` reads names), a ``VideoCapture`` frame by its arrival
(OpenCV gives no usable timestamp); the runtime maps an arrival onto the IMU's clock.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
import time
from pathlib import Path

import numpy as np

from vanav.errors import InputError
from vanav.live.worker import orphaned
from vanav.suite import Suite, suite_from_dict

__all__ = ["CameraWorker", "check_source"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".bmp", ".tif", ".tiff")


def check_source(source: str) -> None:
    """Stop with one line when ``source`` cannot give frames: a folder that is not there, a file
    that is not there, a device index or stream OpenCV cannot open (checked by opening it once)."""
    import cv2

    path = Path(source)
    if path.is_dir():
        return
    if not source.isdigit() and "://" not in source and "!" not in source and not path.exists():
        raise InputError(f"--camera {source}: no such file or folder (or a device index, an RTSP URL, a GStreamer "
                         "pipeline)")
    cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
    ok = cap.isOpened()
    cap.release()
    if not ok:
        raise InputError(f"--camera {source}: OpenCV cannot open it")


def _frames(source: str, stop):
    """``(stamp_ns or None, gray image, name)`` as they appear, until ``stop`` is set."""
    import cv2

    path = Path(source)
    if path.is_dir():
        from vanav.vision.frontend import _stamp_from_name

        seen: set = set()
        while not stop.is_set():
            new = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.name not in seen)
            if not new:
                time.sleep(0.01)
                continue
            for p in new:
                seen.add(p.name)
                t = _stamp_from_name(p.stem)
                img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                yield (None if t is None else int(round(t * 1e9))), img, p.name
        return
    cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
    if not cap.isOpened():
        raise InputError(f"--camera {source}: OpenCV cannot open it (a device index, a file, an RTSP URL or a "
                         "GStreamer pipeline)")
    k = 0
    while not stop.is_set():
        ok, frame = cap.read()
        if not ok:
            break
        gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        k += 1
        yield None, gray, f"frame {k}"
    cap.release()


class _StopOrOrphaned:
    """Set when the runtime sets it, or has died without doing so (a kill, an ``os._exit``)."""

    def __init__(self, event):
        self.event = event

    def is_set(self) -> bool:
        return self.event.is_set() or orphaned()


def _work(source: str, suite_dict: dict, out, stop) -> None:
    """The worker process: detect and estimate the bundle pose of every frame, put
    ``(stamp_ns or None, rows, arrival_monotonic, counts)`` on ``out`` (a row per bundle seen)."""
    from vanav.models.tags import fixed_rows
    from vanav.vision.frontend import detect_poses

    from vanav.live.worker import ignore_stop_signals

    ignore_stop_signals()
    suite = suite_from_dict(suite_dict, "live suite")
    stop = _StopOrOrphaned(stop)
    try:
        for stamp_ns, img, name in _frames(source, stop):
            arrival = time.monotonic()
            t = 0.0 if stamp_ns is None else stamp_ns * 1e-9
            table, counts = detect_poses([(t, img, name)], suite)
            rows = [r[1:] for r in fixed_rows(table)]  # one bundle pose per bundle the frame sees
            out.put((stamp_ns, rows, arrival, counts.frames, counts.unreadable))
    except InputError as exc:
        out.put(("error", str(exc)))
    out.put(("end", None))


class CameraWorker:
    """Runs :func:`_work` in a process; ``on_pose(stamp_ns or None, row, arrival)`` for each
    frame with a bundle pose (from a thread of this process)."""

    def __init__(self, source: str, suite: Suite, on_pose):
        ctx = mp.get_context("spawn")  # no fork of a process with threads
        self.out = ctx.Queue(maxsize=64)
        self.stop_event = ctx.Event()
        self.proc = ctx.Process(target=_work, args=(str(source), suite.to_dict(), self.out, self.stop_event),
                                name="vanav-camera", daemon=True)
        self.on_pose = on_pose
        self.counts = {"frames": 0, "poses": 0, "unreadable": 0}
        self.error = None
        self._thread = threading.Thread(target=self._pump, name="camera-pump", daemon=True)
        self.ended = threading.Event()

    def start(self) -> "CameraWorker":
        from vanav.live.worker import start_shielded

        start_shielded(self.proc)
        self._thread.start()
        return self

    def _pump(self) -> None:
        while True:
            try:
                item = self.out.get(timeout=0.2)
            except queue.Empty:
                if not self.proc.is_alive():
                    break
                continue
            if item[0] == "end":
                break
            if item[0] == "error":
                self.error = item[1]
                continue
            stamp_ns, rows, arrival, frames, unreadable = item
            self.counts["frames"] += frames
            self.counts["unreadable"] += unreadable
            for row in rows:
                self.counts["poses"] += 1
                self.on_pose(stamp_ns, np.asarray(row), arrival)
        self.ended.set()

    def stop(self) -> None:
        self.stop_event.set()
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.terminate()
        self._thread.join(timeout=2.0)
