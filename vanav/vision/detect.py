"""AprilTag 36h11 detection: OpenCV's ArUco detector, then sub-pixel corners from the tag's edges.

``cv2.aruco`` with ``DICT_APRILTAG_36h11`` finds and decodes the tags (quads, bits, Hamming
check); its corners are then refined from the tag's edges, in two passes: along each of the four
sides of the black border the intensity step is located to a fraction of a pixel -- first at the
peak of the gradient along the side's normal (a parabola through the three samples around it),
then, with the profiles centred on the edge the first pass found, at the centroid of the squared
rising gradient across the profile (the AprilTag library's ``refine_edges`` weighting; the peak
alone is noisy, the centroid alone is pulled towards wherever the profile was centred) -- a line
is fitted through these edge points, and each corner is the intersection of its two sides.

A second look recovers small tags: the detector's rejected candidates (quads whose bits it could
not read, mostly tags of 12-20 px side, whose cells it samples too coarsely) have their corners
refined the same way (or keep the detector's own where the fitted ones give no code: tags under
12 px, whose edge fit can lock onto the data cells) and their 8 x 8 cells read again at each
cell's centre (exact bilinear values through the quad's homography), sharpened by half a
Laplacian of the cell grid (with the white ring around the tag; the C library's
``decode_sharpening`` idea, which undoes the blur a small or moving tag spreads into neighbouring
cells), against a threshold half-way between the black border and the bright cells. A candidate
counts only if at most two of its 28 border cells read white and its 36 bits lie within 2 bits of
a 36h11 code (the C library's default; 3 gave a wrong ID on the real images).

A quad finder of the AprilTag library's kind (:mod:`vanav.vision.quads`: regions of a
local-extrema threshold, the boundary between each black and white pair, four lines fitted to
it) proposes the quads OpenCV never does -- large, blurred tags at a strong slant, whose black
border is wider than every window of OpenCV's adaptive threshold, and tags of about 10 px --
and its quads whose centre lies in no tag found so far are read as the rejected candidates are.

Measured on real photographs of 36h11 tags (the duckietown AprilTag test images) against the
AprilTag 3 C library (tests, benchmark): OpenCV's own corner refinements agree to 0.8-1 px (subpix, contour) or
miss tags (its AprilTag refinement); the edge fit agrees to about 0.1 px (0.2-0.3 px with the
peak alone), and on rendered frames lies as close to the true corners as the C library's.

Corner order and pixel convention (``Detection.corners``, 4 x 2): AprilTag's order -- as seen on
an upright tag, bottom-left, bottom-right, top-right, top-left (counter-clockwise with the image
``y`` axis up) -- in OpenCV's pixel convention (the centre of the top-left pixel is ``(0, 0)``,
the one ``cv2.solvePnP`` and the camera matrix use). The AprilTag C library reports corners
half a pixel further right and down (``+0.5, +0.5``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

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


def refine_corners(img: np.ndarray, corners: np.ndarray, samples: int = 24, reach: float = 2.5,
                   step: float = 0.5) -> np.ndarray | None:
    """Corners from lines fitted to the tag's four border edges (see the module doc).

    ``img`` float32 (the grey values); ``corners`` (4 x 2) in any cyclic order; the same order
    comes back. ``None`` if an edge could not be fitted (too small, too blurred, at the image
    border)."""
    out = np.empty((4, 2))
    f = np.ascontiguousarray(img, dtype=np.float32)
    ok = _refine_edges(f, np.ascontiguousarray(corners, dtype=np.float64), samples, reach, step, out)
    if ok:  # the second pass: the same profiles centred on the edges the first found
        out2 = np.empty((4, 2))
        if _refine_edges(f, out.copy(), samples, reach, step, out2, True):
            out = out2
    return out if ok else None


@njit(cache=True)
def _sample(img, x, y):
    """Bilinear grey value at ``(x, y)``, clamped inside the image."""
    h, w = img.shape
    x = min(max(x, 0.0), w - 1.001)
    y = min(max(y, 0.0), h - 1.001)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    fx, fy = x - x0, y - y0
    a, b = img[y0, x0], img[y0, x0 + 1]
    c, d = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


@njit(cache=True)
def _refine_edges(img, c, samples, reach, step, out, centroid=False):
    """:func:`refine_corners` compiled, one pass: per side, the intensity profile along the side's
    normal at up to ``samples`` points, the edge located by the gradient's peak (a parabola) or,
    ``centroid``, by the centroid of the squared rising gradient, a total-least-squares line
    through those edge points (the principal axis of their scatter); each corner where its two
    sides meet. False where a side is too short, too weak or the fit runs off."""
    m = int(math.floor((2.0 * reach + 1e-9) / step)) + 1
    cx = 0.25 * (c[0, 0] + c[1, 0] + c[2, 0] + c[3, 0])
    cy = 0.25 * (c[0, 1] + c[1, 1] + c[2, 1] + c[3, 1])
    lines = np.empty((4, 3))  # normal x, normal y, offset
    prof = np.empty(m)
    span = int(round(1.0 / step))
    ex = np.empty(samples)
    ey = np.empty(samples)
    for i in range(4):
        px, py = c[i, 0], c[i, 1]
        dx, dy = c[(i + 1) % 4, 0] - px, c[(i + 1) % 4, 1] - py
        L = math.hypot(dx, dy)
        if L < 6.0:
            return False
        nx, ny = -dy / L, dx / L
        if nx * (cx - px) + ny * (cy - py) > 0:  # the normal points out of the tag: dark inside, bright outside
            nx, ny = -nx, -ny
        ns = max(4, min(samples, int(L / 2)))
        if ns > ex.size:
            ex = np.empty(ns)
            ey = np.empty(ns)
        n_ok = 0
        for j in range(ns):
            sj = 0.12 + (0.88 - 0.12) * j / (ns - 1)
            bx, by = px + sj * dx, py + sj * dy
            for k in range(m):
                o = -reach + k * step
                prof[k] = _sample(img, bx + o * nx, by + o * ny)
            kbest, gbest = 0, prof[1] - prof[0]
            for k in range(1, m - 1):
                g = prof[k + 1] - prof[k]
                if g > gbest:
                    kbest, gbest = k, g
            if kbest == 0 or kbest >= m - 2 or gbest <= 4.0:
                continue
            if centroid:
                # the centroid of the squared rising gradient (over +-1 px) across the whole
                # profile, which is centred on the edge the first pass found
                Mn, Mc = 0.0, 0.0
                for k in range(span, m - span):
                    g = prof[k + span] - prof[k - span]
                    if g > 0.0:
                        Mn += g * g * k
                        Mc += g * g
                if Mc <= 0.0:
                    continue
                t = -reach + (Mn / Mc) * step
            else:
                g0, g1, g2 = prof[kbest] - prof[kbest - 1], gbest, prof[kbest + 2] - prof[kbest + 1]
                den = g0 - 2 * g1 + g2
                frac = 0.5 * (g0 - g2) / den if abs(den) > 1e-9 else 0.0
                t = -reach + (kbest + 0.5 + min(max(frac, -0.5), 0.5)) * step  # the gradient sits between samples
            ex[n_ok] = bx + t * nx
            ey[n_ok] = by + t * ny
            n_ok += 1
        if n_ok < 3:
            return False
        mx, my = 0.0, 0.0
        for j in range(n_ok):
            mx += ex[j]
            my += ey[j]
        mx /= n_ok
        my /= n_ok
        sxx, sxy, syy = 0.0, 0.0, 0.0
        for j in range(n_ok):
            ux, uy = ex[j] - mx, ey[j] - my
            sxx += ux * ux
            sxy += ux * uy
            syy += uy * uy
        ang = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # the principal axis: the line's direction
        lx, ly = -math.sin(ang), math.cos(ang)
        lines[i, 0], lines[i, 1], lines[i, 2] = lx, ly, lx * mx + ly * my
    for i in range(4):
        a1, b1, d1 = lines[(i - 1) % 4, 0], lines[(i - 1) % 4, 1], lines[(i - 1) % 4, 2]
        a2, b2, d2 = lines[i, 0], lines[i, 1], lines[i, 2]
        det = a1 * b2 - a2 * b1
        if abs(det) < 1e-6:
            return False
        out[i, 0] = (d1 * b2 - d2 * b1) / det
        out[i, 1] = (a1 * d2 - a2 * d1) / det
    worst = 0.0
    for i in range(4):
        worst = max(worst, math.hypot(out[i, 0] - c[i, 0], out[i, 1] - c[i, 1]))
    return worst <= 3.0  # beyond: the fit ran off, keep the detector's corners


_CELLS = 8  # 36h11: 6 x 6 data cells inside a one-cell black border
# OpenCV's CORNER_REFINE_SUBPIX defaults (window 5, 30 iterations, 0.1 px), for the second look's tags
_SUBPIX_STOP = (cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS, 30, 0.1)


def read_cells(img: np.ndarray, quad: np.ndarray, dictionary, max_bits: int = 2, sharpen: float = 0.5,
               max_border: int = 2, min_contrast: float = 12.0) -> tuple[int, int] | None:
    """``(id, rotation)`` of the 36h11 code inside ``quad`` (4 x 2, OpenCV's clockwise candidate
    order) or ``None``: the second look of the module doc. ``rotation`` as ``Dictionary.identify``.
    ``img``: the grey values as float32 (other types are converted, at the cost of a copy)."""
    bits = np.empty((_CELLS - 2, _CELLS - 2), np.uint8)
    f = img if img.dtype == np.float32 and img.flags.c_contiguous else np.ascontiguousarray(img, dtype=np.float32)
    if not _read_grid(f, np.ascontiguousarray(quad, dtype=np.float64), sharpen, max_border, min_contrast, bits):
        return None
    ok, idx, rot = dictionary.identify(bits, max_bits / dictionary.maxCorrectionBits)
    return (int(idx), int(rot)) if ok else None


def _read(img, quad, dictionary):
    """:func:`read_cells` sharpened, then (a large blurred tag, whose cells the sharpening
    overshoots) plain."""
    got = read_cells(img, quad, dictionary)
    return got if got is not None else read_cells(img, quad, dictionary, sharpen=0.0)


@njit(cache=True)
def _read_grid(img, q, sharpen, max_border, min_contrast, bits):
    """The cell grid of :func:`read_cells`: the homography of the unit square onto ``q`` (corner
    0 at ``(0, 0)``, then clockwise), the grey value at each cell's centre of the 10 x 10 grid
    (the tag and the white ring around it), sharpened; ``bits`` gets the 6 x 6 data cells. False
    where the contrast is too low or the border does not read black."""
    n = _CELLS + 2
    dx1, dx2, dx3 = q[1, 0] - q[2, 0], q[3, 0] - q[2, 0], q[0, 0] - q[1, 0] + q[2, 0] - q[3, 0]
    dy1, dy2, dy3 = q[1, 1] - q[2, 1], q[3, 1] - q[2, 1], q[0, 1] - q[1, 1] + q[2, 1] - q[3, 1]
    den = dx1 * dy2 - dx2 * dy1
    if abs(den) < 1e-12:
        return False
    g, h = (dx3 * dy2 - dx2 * dy3) / den, (dx1 * dy3 - dx3 * dy1) / den
    a, b, c = q[1, 0] - q[0, 0] + g * q[1, 0], q[3, 0] - q[0, 0] + h * q[3, 0], q[0, 0]
    d, e, f = q[1, 1] - q[0, 1] + g * q[1, 1], q[3, 1] - q[0, 1] + h * q[3, 1], q[0, 1]
    v = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            u, w = (j - 0.5) / _CELLS, (i - 0.5) / _CELLS  # the centre of cell (i - 1, j - 1)
            z = g * u + h * w + 1.0
            if abs(z) < 1e-12:
                return False
            v[i, j] = _sample(img, (a * u + b * w + c) / z, (d * u + e * w + f) / z)
    m = np.empty((_CELLS, _CELLS))  # a Laplacian takes back the blur spread into the neighbours
    for i in range(_CELLS):
        for j in range(_CELLS):
            x = v[i + 1, j + 1]
            m[i, j] = x + sharpen * (4.0 * x - v[i, j + 1] - v[i + 2, j + 1] - v[i + 1, j] - v[i + 1, j + 2])
    border = np.empty(4 * (_CELLS - 1))
    k = 0
    for i in range(_CELLS):
        for j in range(_CELLS):
            if i == 0 or j == 0 or i == _CELLS - 1 or j == _CELLS - 1:
                border[k] = m[i, j]
                k += 1
    inner = m[1:-1, 1:-1].copy()
    black, white = np.median(border), np.percentile(inner, 90.0)
    if white - black < min_contrast:
        return False
    thr = 0.5 * (black + white)
    if np.sum(border > thr) > max_border:
        return False
    for i in range(_CELLS - 2):
        for j in range(_CELLS - 2):
            bits[i, j] = 1 if inner[i, j] > thr else 0
    return True


class TagDetector:
    """A configured 36h11 detector; :meth:`detect` takes a grayscale (uint8) image.

    ``ids``: keep only these tag IDs (the bundle's lookup table); ``None`` keeps every 36h11 tag.
    ``refine``: ``"edges"`` (default, see the module doc), ``"subpix"`` (OpenCV's), ``"none"``.
    ``second_look``: read OpenCV's rejected candidates again; ``quad_finder``: propose quads of
    our own as well (:func:`vanav.vision.quads.find_quads`, on the image shrunk by
    ``quad_decimate``; ``quad_contrast``: the grey-level range below which a region takes no side).
    """

    def __init__(self, ids=None, refine: str = "edges", min_perimeter_rate: float = 0.01,
                 second_look: bool = True, quad_finder: bool = True, quad_decimate: int = 1,
                 quad_contrast: int = 15):
        if refine not in ("edges", "subpix", "none"):
            raise ValueError(f"refine must be edges, subpix or none, not {refine!r}")
        if not (isinstance(quad_decimate, (int, np.integer)) and quad_decimate >= 1):
            raise ValueError(f"quad_decimate must be a whole number >= 1, not {quad_decimate!r}")
        if not 1 <= quad_contrast <= 255:
            raise ValueError(f"quad_contrast must lie in 1..255, not {quad_contrast!r}")
        dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        self._dictionary = dic
        self.second_look = bool(second_look)
        self.quad_finder = bool(quad_finder)
        self.quad_decimate = quad_decimate
        self.quad_contrast = int(quad_contrast)
        self._workspace = None
        p = cv2.aruco.DetectorParameters()
        p.minMarkerPerimeterRate = min_perimeter_rate  # small, distant tags (default 0.03 of the image)
        # up to 4 of 36h11's 5 correctable bits (OpenCV's default: 3): 70 instead of 68 of the 71
        # reference tags, no false detections on the real images or on random block images
        p.errorCorrectionRate = 0.8
        # candidates closer than this share of their perimeter count as one (OpenCV: 0.125, which
        # under motion blur keeps a border's inner contour instead of the tag): 0.05 reads 3 more
        # of 90 blurred tags and one more slanted DSLR tag, loses none, adds no false detection
        p.minMarkerDistanceRate = 0.05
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
        if self.quad_finder:
            out += self._second_look(img, fimg, self._own_quads(img, out), {d.id for d in out})
        out.sort(key=lambda d: d.id)
        return out

    def _own_quads(self, img, found) -> list:
        """The quads of :func:`vanav.vision.quads.find_quads` whose centre lies in no tag found
        so far, as ``cv2.aruco`` gives its candidates (``(1, 4, 2)`` float32 each)."""
        from vanav.vision.quads import Workspace, find_quads

        if self._workspace is None:
            self._workspace = Workspace()
        quads = find_quads(img, decimate=self.quad_decimate, min_contrast=self.quad_contrast, workspace=self._workspace)
        if not len(quads):
            return []
        keep = np.ones(len(quads), bool)
        if found:  # inside a found tag's (convex) quad: on the same side of all four sides
            c = np.array([d.corners for d in found])  # (F, 4, 2)
            e = np.roll(c, -1, axis=1) - c
            r = quads.mean(axis=1)[:, None, None, :] - c[None]  # (Q, F, 4, 2)
            cross = e[None, :, :, 0] * r[..., 1] - e[None, :, :, 1] * r[..., 0]
            inside = np.all(cross >= 0, axis=2) | np.all(cross <= 0, axis=2)
            keep = ~np.any(inside, axis=1)
        return [q.reshape(1, 4, 2).astype(np.float32) for q in quads[keep]]

    def _second_look(self, img, fimg, rejected, found: set) -> list[Detection]:
        """Tags among the rejected candidates. The cells are read through the edge-fitted corners
        whatever ``refine`` says; the corners reported are those ``refine`` asks for, as for the
        first pass's tags."""
        out = []
        for q in rejected:
            raw = q.reshape(4, 2).astype(float)
            fitted = refine_corners(fimg, raw)
            got = _read(fimg, raw if fitted is None else fitted, self._dictionary)
            if got is None and fitted is not None:
                # a tag of under 12 px: the edge fit can lock onto its data cells' edges; the
                # detector's own corners then read where the fitted ones do not (and are kept)
                got, fitted = _read(fimg, raw, self._dictionary), None
            if got is None:
                continue
            tid, rot = got
            if tid in found or (self.ids is not None and tid not in self.ids):
                continue
            found.add(tid)
            if self.refine == "edges" and fitted is not None:
                c = fitted
            elif self.refine == "subpix":
                c = cv2.cornerSubPix(img, raw.astype(np.float32).reshape(-1, 1, 2), (5, 5), (-1, -1), _SUBPIX_STOP)
                c = c.reshape(4, 2).astype(float)
            else:
                c = raw
            # the detector's own step: rotate the candidate's corners to the code's orientation
            out.append(Detection(tid, np.roll(c, rot, axis=0)[_ARUCO_TO_APRILTAG]))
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
