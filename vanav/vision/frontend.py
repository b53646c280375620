"""The fiducial front end: camera images in, ``tag_pose.csv`` out (``vanav detect``).

Sources (:func:`image_source`):

* a folder of images (``.png``, ``.jpg``, ``.pgm``, ...) with an ``index.csv`` (``t,file``), or
  the time in each file name (the last number in the stem: seconds, or integer nanoseconds
  when it exceeds 1e12);
* a ROS bag with ``sensor_msgs/Image`` (``mono8``, ``bgr8``, ``rgb8``, ``bgra8``, ``rgba8``)
  or ``sensor_msgs/CompressedImage`` on ``[topics] images`` (extension).

Each frame: :class:`~vanav.vision.TagDetector` restricted to the bundle's IDs, then
:func:`~vanav.vision.bundle.estimate_bundle_pose`; every pose is written (the backends apply
Algorithm 1 themselves) and the counts say how many frames, detections, poses, accepted and
rejected poses (by reason) there were. Unreadable frames and frames whose time does not increase
are skipped and counted.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vanav.errors import InputError
from vanav.io import is_bag
from vanav.streams import TAG_CORNER_COLUMNS, TAG_COV_COLUMNS, Table
from vanav.models import TagSite
from vanav.vision.bundle import BundleLayout, estimate_bundle_pose
from vanav.vision.detect import TagDetector

__all__ = ["image_source", "decode_image", "detect_poses", "DetectCounts", "TAG_POSE_COLUMNS", "IMAGE_EXTENSIONS"]

TAG_POSE_COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "n_tags") + TAG_COV_COLUMNS
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")
_NUM = re.compile(r"[-+]?\d+(?:\.\d+)?")


@dataclass
class DetectCounts:
    frames: int = 0
    unreadable: int = 0
    out_of_order: int = 0
    with_tags: int = 0
    detections: int = 0
    poses: int = 0
    accepted: int = 0
    rejected: dict = field(default_factory=dict)
    stopped: str | None = None  # why the source ended early (the frames before it are kept)
    wrong_size: int = 0  # frames of another size than the camera's image_size (the wrong camera?)
    size_seen: tuple | None = None  # the first such frame's width and height
    duplicate_id: int = 0  # tags whose ID another tag of the frame has too (their corners not written)

    def __str__(self) -> str:
        rej = ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v) or "none"
        size = (f", {self.wrong_size} of {self.size_seen[0]}x{self.size_seen[1]} pixels, not the camera's"
                if self.wrong_size else "")
        out = (f"{self.frames} frames ({self.unreadable} unreadable, {self.out_of_order} out of order{size}), "
               f"{self.with_tags} with bundle tags, {self.detections} tag detections, {self.poses} bundle poses: "
               f"{self.accepted} accepted by Algorithm 1, rejected: {rej}")
        if self.duplicate_id:
            out += f"; {self.duplicate_id} tags of an ID seen twice in a frame (their corners not written)"
        return out + (f"; STOPPED EARLY: {self.stopped}" if self.stopped else "")


def _stamp_from_name(stem: str) -> float | None:
    nums = _NUM.findall(stem)
    if not nums:
        return None
    v = float(nums[-1])
    return v * 1e-9 if v > 1e12 else v


def _folder_frames(folder: Path):
    index = folder / "index.csv"
    if index.exists():
        with open(index, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
        if not rows or [c.strip() for c in rows[0][:2]] != ["t", "file"]:
            raise InputError(f"{index}: header must start with 't,file'")
        items = []
        for k, r in enumerate(rows[1:], start=2):
            if len(r) < 2:
                raise InputError(f"{index}: line {k}: expected t,file")
            try:
                items.append((float(r[0]), folder / r[1].strip()))
            except ValueError:
                raise InputError(f"{index}: line {k}, column 't': {r[0]!r} is not a number") from None
    else:
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise InputError(f"{folder}: no images ({', '.join(IMAGE_EXTENSIONS)}) and no index.csv")
        items = []
        for p in files:
            t = _stamp_from_name(p.stem)
            if t is None:
                raise InputError(f"{p}: no time in the file name (give an index.csv with t,file)")
            items.append((t, p))
        items.sort(key=lambda tp: tp[0])
    for t, p in items:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        yield t, img, p.name


def decode_image(msg):
    """A grayscale uint8 array from ``sensor_msgs/Image`` or ``CompressedImage`` (None if unsupported)."""
    if hasattr(msg, "format"):  # CompressedImage
        return cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_GRAYSCALE)
    enc = msg.encoding.lower()
    buf = np.frombuffer(bytes(msg.data), np.uint8)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if buf.size < h * step:
        return None
    rows = buf[: h * step].reshape(h, step)
    if enc in ("mono8", "8uc1"):
        return np.ascontiguousarray(rows[:, :w])
    ch = {"bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4}.get(enc)
    if ch is None:
        return None
    img = rows[:, : w * ch].reshape(h, w, ch)
    code = {"bgr8": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY, "bgra8": cv2.COLOR_BGRA2GRAY,
            "rgba8": cv2.COLOR_RGBA2GRAY}[enc]
    return cv2.cvtColor(np.ascontiguousarray(img), code)


def _first_stamp_ns(reader, topic: str) -> int | None:
    conns = [c for c in reader.connections if c.topic == topic]
    for conn, _, raw in reader.messages(connections=conns):
        st = reader.deserialize(raw, conn.msgtype).header.stamp
        return int(st.sec) * 1_000_000_000 + int(st.nanosec)
    return None


def _bag_frames(path: Path, topic: str, t0_ns: int | None, imu_topic: str):
    """The frames of a bag; damage (a truncated bag, a bad chunk) ends them with an InputError
    naming the bag (:func:`detect_poses` keeps the frames read before it)."""
    try:
        yield from _bag_frames_unchecked(path, topic, t0_ns, imu_topic)
    except InputError:
        raise
    except Exception as exc:  # rosbags' reader errors: truncated chunks, bad headers, unknown storage
        raise InputError(f"{path}: cannot read the bag ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None


def _bag_frames_unchecked(path: Path, topic: str, t0_ns: int | None, imu_topic: str):
    from rosbags.highlevel import AnyReader  # rosbags loads only for a bag

    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            topics = sorted({c.topic for c in reader.connections})
            raise InputError(f"{path}: no topic {topic} (set [topics] images; the bag has {', '.join(topics)})")
        if not t0_ns:  # the clock vanav.load gives the same bag: [dataset] t0_ns, else the first IMU stamp
            t0_ns = _first_stamp_ns(reader, imu_topic) or _first_stamp_ns(reader, topic) or 0
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            st = msg.header.stamp
            ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
            yield (ns - t0_ns) * 1e-9, decode_image(msg), f"{topic}@{st.sec}.{st.nanosec:09d}"


def image_source(path, topic: str | None = None, t0_ns: int | None = None, imu_topic: str = "/adis_imu"):
    """``(t, gray or None, name)`` for every frame of a folder or bag (see the module doc). Bag
    times are on the clock :func:`vanav.load` gives that bag (``t0_ns``, else its first IMU stamp)."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if is_bag(p):
        return _bag_frames(p, topic or "/zed2i/zed_node/left/image_rect_gray", t0_ns, imu_topic)
    if p.is_dir():
        return _folder_frames(p)
    raise InputError(f"{p}: not an image folder or a ROS bag")


def frame_problem(img, image_size) -> str | None:
    """What keeps a frame from being detected with a camera of ``image_size`` (width, height):
    ``"unreadable"`` (no 2-D grey image, or under 8 px a side), ``"wrong_size"`` (another size
    than the camera's: another camera's frame, whose intrinsics these are not), or ``None``."""
    if img is None or img.ndim != 2 or min(img.shape) < 8:
        return "unreadable"
    if (img.shape[1], img.shape[0]) != tuple(int(v) for v in image_size):
        return "wrong_size"
    return None


def frames_until_damage(frames, stopped: list):
    """The frames of a source as they come; damage part-way (an :class:`InputError` after the
    first frame) ends them with its reason appended to ``stopped``, damage before any raises."""
    n = 0
    it = iter(frames)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except InputError as exc:
            if n == 0:
                raise
            stopped.append(str(exc))
            return
        n += 1
        yield item


def detect_poses(frames, suite, progress: bool = False, total: int | None = None,
                 camera: int = 0, corners: list | None = None) -> tuple[Table, DetectCounts]:
    """Bundle poses (``tag_pose.csv``'s table, with covariance) of every frame of camera number
    ``camera`` and the counts: one row per bundle a frame sees (with a ``bundle`` column when the
    suite has several bundles, a ``camera`` column when it has several cameras).

    ``corners``: a list that receives the ``tag_detections`` table, every detected tag of the
    suite's bundles with its corners (an ID twice in one frame is ambiguous: left out, counted as
    ``duplicate_id``)."""
    if suite.tags is None or suite.camera is None:
        raise InputError("vanav detect: the suite needs [camera] (intrinsics) and [tags] (bundle layout)")
    cam, tags = suite.cameras[camera], suite.tags
    layouts = [BundleLayout.from_config(tags, b) for b in range(len(tags.bundles))]
    models = TagSite.from_suite(suite).by_camera[camera]
    several = len(layouts) > 1  # then each row names its bundle
    cams = len(suite.cameras) > 1  # and its camera
    det = TagDetector(ids=tags.all_ids)
    K, dist = cam.K, np.asarray(cam.distortion, dtype=float)
    sigma, tag_sigma = cam.pixel_sigma, cam.tag_sigma_px
    counts = DetectCounts(rejected={"too_few_tags": 0, "too_far": 0, "no_pose": 0})
    rows, corner_rows = [], []
    iu = np.triu_indices(6)
    t_last = -np.inf
    bar = None
    if progress:
        bar = tqdm(total=total, desc="detect", unit="frame")
    stopped: list = []
    for t, img, name in frames_until_damage(frames, stopped):
        if bar is not None:
            bar.update()
        counts.frames += 1
        if img is None:
            counts.unreadable += 1
            continue
        if not t > t_last:
            counts.out_of_order += 1
            continue
        problem = frame_problem(img, cam.image_size)
        if problem == "wrong_size":
            counts.wrong_size += 1
            counts.size_seen = counts.size_seen or (img.shape[1], img.shape[0])
            continue
        if problem:
            counts.unreadable += 1
            continue
        t_last = t
        dets = det.detect(img)
        if not dets:
            continue
        counts.with_tags += 1
        counts.detections += len(dets)
        if corners is not None:
            ids = [d.id for d in dets]
            for d in sorted(dets, key=lambda d: d.id):
                if ids.count(d.id) > 1:
                    counts.duplicate_id += 1
                    continue
                corner_rows.append(np.concatenate([[t, d.id], np.asarray(d.corners, dtype=float).ravel(),
                                                   [camera] if cams else []]))
        for b, layout in enumerate(layouts):  # Algorithm 1 per bundle: a frame may see several
            mine = [d for d in dets if d.id in layout.centres]
            if not mine:
                continue
            pose = estimate_bundle_pose(mine, layout, K, dist, sigma, tag_sigma)
            if pose is None:
                counts.rejected["no_pose"] += 1
                continue
            counts.poses += 1
            why = models[b].reject_reason(pose.t, pose.n_tags)
            if why:
                counts.rejected[why] += 1
            else:
                counts.accepted += 1
            rows.append(np.concatenate([[t], pose.t, pose.q, [pose.n_tags], pose.cov[iu], [b] if several else [],
                                        [camera] if cams else []]))
    if bar is not None:
        bar.close()
    counts.stopped = stopped[0] if stopped else None  # the frames before the damage are kept
    columns = TAG_POSE_COLUMNS + (("bundle",) if several else ()) + (("camera",) if cams else ())
    data = np.array(rows) if rows else np.zeros((0, len(columns)))
    if corners is not None:
        cc = ("t", "id") + TAG_CORNER_COLUMNS + (("camera",) if cams else ())
        corners.append(Table(cc, np.array(corner_rows) if corner_rows else np.zeros((0, len(cc)))))
    return Table(columns, data), counts


def count_frames(path) -> int | None:
    p = Path(path)
    if p.is_dir():
        idx = p / "index.csv"
        if idx.exists():
            return max(sum(1 for _ in open(idx, encoding="utf-8")) - 1, 0)
        return sum(1 for q in p.iterdir() if q.suffix.lower() in IMAGE_EXTENSIONS)
    return None
