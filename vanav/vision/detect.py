"""AprilTag 36h11 detection: OpenCV's ArUco detector, then sub-pixel corners from the tag's edges.

``cv2.aruco`` with ``DICT_APRILTAG_36h11`` finds and decodes the tags (quads, bits, Hamming
check); its corners are then refined the way the AprilTag library's ``refine_edges`` does it: along
each of the four sides of the black border the intensity step is located to a fraction of a pixel
(the peak of the gradient along the side's normal, by a parabola through the three samples around
it), a line is fitted through these edge points, and each corner is the intersection of its two
sides.

A second look recovers small tags: the detector's rejected candidates (quads whose bits it could
not read, mostly tags of 12-20 px side, whose cells it samples too coarsely) have their corners
refined the same way and their 8 x 8 cells read again at each cell's centre, bilinearly, sharpened by
half a Laplacian of the cell grid (with the white ring around the tag; the C library's
``decode_sharpening`` idea, which undoes the blur a small or moving tag spreads into neighbouring
cells), against a threshold half-way between the black border and the bright cells. A candidate
counts only if at most two of its 28 border cells read white and its 36 bits lie within 2 bits of
a 36h11 code (the C library's default; 3 gave a wrong ID on the real images).

Measured on the real images of ``shared/data/apriltag-duckietown`` against the AprilTag 3 C
library (tests, benchmark): OpenCV's own corner refinements agree to 0.8-1 px (subpix, contour) or
miss tags (its AprilTag refinement); the edge fit agrees to about 0.2 px.

Corner order and pixel convention (``Detection.corners``, 4 x 2): AprilTag's order -- as seen on
an upright tag, bottom-left, bottom-right, top-right, top-left (counter-clockwise with the image
``y`` axis up) -- in OpenCV's pixel convention (the centre of the top-left pixel is ``(0, 0)``,
the one ``cv2.solvePnP`` and the camera matrix use). The AprilTag C library reports corners
half a pixel further right and down (``+0.5, +0.5``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Detection", "TagDetector", "detect_tags", "APRILTAG_TO_OPENCV_SHIFT"]

#: AprilTag C library corners = vanav corners + this shift
APRILTAG_TO_OPENCV_SHIFT = 0.5

# cv2.aruco returns its corners clockwise from the tag's top-left; AprilTag's order from them:
_ARUCO_TO_APRILTAG = np.array([1, 0, 3, 2])


@dataclass(frozen=True)
class Detection:
    """One decoded tag: ``id`` and ``corners`` (4 x 2 px, see the module doc)."""

    id: int
    corners: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return self.corners.mean(axis=0)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = img.shape
    x = np.clip(x, 0.0, w - 1.001)
    y = np.clip(y, 0.0, h - 1.001)
    x0 = np.floor(x).astype(np.intp)
    y0 = np.floor(y).astype(np.intp)
    fx, fy = x - x0, y - y0
    a = img[y0, x0]
    b = img[y0, x0 + 1]
    c = img[y0 + 1, x0]
    d = img[y0 + 1, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def refine_corners(img: np.ndarray, corners: np.ndarray, samples: int = 24, reach: float = 2.5,
                   step: float = 0.5) -> np.ndarray | None:
    """Corners from lines fitted to the tag's four border edges (see the module doc).

    ``corners`` (4 x 2) in any cyclic order; the same order comes back. ``None`` if an edge could
    not be fitted (too small, too blurred, at the image border)."""
    c = np.asarray(corners, dtype=float)
    centre = c.mean(axis=0)
    lines = []
    offs = np.arange(-reach, reach + 1e-9, step)
    for i in range(4):
        p, q = c[i], c[(i + 1) % 4]
        d = q - p
        L = float(np.hypot(*d))
        if L < 6.0:
            return None
        u = d / L
        n = np.array([-u[1], u[0]])
        if np.dot(n, centre - p) > 0:  # the normal points out of the tag: dark inside, bright outside
            n = -n
        ns = max(4, min(samples, int(L / 2)))
        s = np.linspace(0.12, 0.88, ns)
        base = p[None, :] + s[:, None] * d[None, :]
        pts = base[:, None, :] + offs[None, :, None] * n[None, None, :]
        prof = _bilinear(img, pts[..., 0], pts[..., 1])  # (ns, m): inside (dark) -> outside (bright)
        grad = np.diff(prof, axis=1)
        k = np.argmax(grad, axis=1)
        ok = (k > 0) & (k < grad.shape[1] - 1) & (grad[np.arange(ns), k] > 4.0)
        if ok.sum() < 3:
            return None
        kk = k[ok]
        g0, g1, g2 = grad[ok, kk - 1], grad[ok, kk], grad[ok, kk + 1]
        den = g0 - 2 * g1 + g2
        frac = np.where(np.abs(den) > 1e-9, 0.5 * (g0 - g2) / den, 0.0)
        t = offs[0] + (kk + 0.5 + np.clip(frac, -0.5, 0.5)) * step  # the gradient sits between samples
        e = base[ok] + t[:, None] * n[None, :]
        mu = e.mean(axis=0)
        _, _, vt = np.linalg.svd(e - mu, full_matrices=False)
        direction = vt[0]
        normal = np.array([-direction[1], direction[0]])
        lines.append((normal, float(normal @ mu)))
    out = np.empty((4, 2))
    for i in range(4):
        (n1, d1), (n2, d2) = lines[(i - 1) % 4], lines[i]
        A = np.array([n1, n2])
        if abs(np.linalg.det(A)) < 1e-6:
            return None
        out[i] = np.linalg.solve(A, [d1, d2])
    if np.max(np.linalg.norm(out - c, axis=1)) > 3.0:  # the fit ran off: keep the detector's corners
        return None
    return out


_CELLS = 8  # 36h11: 6 x 6 data cells inside a one-cell black border
_SQUARE = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
_j, _i = np.meshgrid(np.arange(-1, _CELLS + 1), np.arange(-1, _CELLS + 1))  # with the white ring around
_CELL_CENTRES = ((np.stack([_j.ravel(), _i.ravel()], axis=1) + 0.5) / _CELLS).astype(np.float32)[None]
_BORDER = np.ones((_CELLS, _CELLS), bool)
_BORDER[1:-1, 1:-1] = False


def read_cells(img: np.ndarray, quad: np.ndarray, dictionary, max_bits: int = 2, sharpen: float = 0.5,
               max_border: int = 2, min_contrast: float = 12.0) -> tuple[int, int] | None:
    """``(id, rotation)`` of the 36h11 code inside ``quad`` (4 x 2, OpenCV's clockwise candidate
    order) or ``None``: the second look of the module doc. ``rotation`` as ``Dictionary.identify``."""
    H = cv2.getPerspectiveTransform(_SQUARE, np.asarray(quad, np.float32))
    p = cv2.perspectiveTransform(_CELL_CENTRES, H)[0]
    n = _CELLS + 2
    v = cv2.remap(img, p[:, :1].copy(), p[:, 1:].copy(), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE).reshape(n, n).astype(np.float64)
    # a Laplacian takes back what the blur of a small or moving tag spread into the neighbours
    c = v[1:-1, 1:-1]
    m = c + sharpen * (4.0 * c - v[:-2, 1:-1] - v[2:, 1:-1] - v[1:-1, :-2] - v[1:-1, 2:])
    inner = m[1:-1, 1:-1]
    black, white = float(np.median(m[_BORDER])), float(np.percentile(inner, 90))
    if white - black < min_contrast:
        return None
    thr = 0.5 * (black + white)
    if np.count_nonzero(m[_BORDER] > thr) > max_border:
        return None
    ok, idx, rot = dictionary.identify((inner > thr).astype(np.uint8), max_bits / dictionary.maxCorrectionBits)
    return (int(idx), int(rot)) if ok else None


class TagDetector:
    """A configured 36h11 detector; :meth:`detect` takes a grayscale (uint8) image.

    ``ids``: keep only these tag IDs (the bundle's lookup table); ``None`` keeps every 36h11 tag.
    ``refine``: ``"edges"`` (default, see the module doc), ``"subpix"`` (OpenCV's), ``"none"``.
    """

    def __init__(self, ids=None, refine: str = "edges", min_perimeter_rate: float = 0.01,
                 second_look: bool = True):
        if refine not in ("edges", "subpix", "none"):
            raise ValueError(f"refine must be edges, subpix or none, not {refine!r}")
        dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        self._dictionary = dic
        self.second_look = bool(second_look)
        p = cv2.aruco.DetectorParameters()
        p.minMarkerPerimeterRate = min_perimeter_rate  # small, distant tags (default 0.03 of the image)
        # up to 4 of 36h11's 5 correctable bits (OpenCV's default: 3): 70 instead of 68 of the 71
        # reference tags, no false detections on the real images or on random block images
        p.errorCorrectionRate = 0.8
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX if refine == "subpix" else cv2.aruco.CORNER_REFINE_NONE
        self._det = cv2.aruco.ArucoDetector(dic, p)
        self.ids = None if ids is None else {int(i) for i in ids}
        self.refine = refine

    def detect(self, gray: np.ndarray) -> list[Detection]:
        img = np.asarray(gray)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.dtype != np.uint8:
            raise ValueError(f"detect_tags: expected an 8-bit image, got {img.dtype}")
        corners, ids, rejected = self._det.detectMarkers(img)
        if ids is None and not (self.second_look and len(rejected)):
            return []
        fimg = img.astype(np.float32) if self.refine == "edges" or self.second_look else None
        out = []
        for c, i in zip(corners, () if ids is None else ids.ravel()):
            tid = int(i)
            if self.ids is not None and tid not in self.ids:
                continue
            c = c.reshape(4, 2).astype(float)[_ARUCO_TO_APRILTAG]
            if self.refine == "edges":
                r = refine_corners(fimg, c)
                if r is not None:
                    c = r
            out.append(Detection(tid, c))
        if self.second_look:
            out += self._second_look(img, fimg, rejected, {d.id for d in out})
        out.sort(key=lambda d: d.id)
        return out

    def _second_look(self, img, fimg, rejected, found: set) -> list[Detection]:
        out = []
        for q in rejected:
            q = q.reshape(4, 2).astype(float)
            r = refine_corners(fimg, q)
            if r is not None:
                q = r
            got = read_cells(img, q, self._dictionary)
            if got is None:
                continue
            tid, rot = got
            if tid in found or (self.ids is not None and tid not in self.ids):
                continue
            found.add(tid)
            # the detector's own step: rotate the candidate's corners to the code's orientation
            out.append(Detection(tid, np.roll(q, rot, axis=0)[_ARUCO_TO_APRILTAG]))
        return out


_DEFAULT: TagDetector | None = None


def detect_tags(gray: np.ndarray, ids=None) -> list[Detection]:
    """Every AprilTag 36h11 in ``gray`` (or only ``ids``), with sub-pixel corners (module doc)."""
    global _DEFAULT
    if ids is not None:
        return TagDetector(ids).detect(gray)
    if _DEFAULT is None:
        _DEFAULT = TagDetector()
    return _DEFAULT.detect(gray)
