"""Quads from the boundaries between black and white regions: the AprilTag library's way.

OpenCV's ArUco detector proposes candidate quads from the contours of an adaptive threshold of
fixed window sizes (3 to 23 px). Where a tag is large, blurred and seen at a slant, its black
border is wider than every window: the threshold breaks it into speckles, the contour never
closes into four sides and the tag is never proposed. The AprilTag C library finds these tags by
another route (Olson 2011; Wang and Olson 2016), which this module follows:

1. **Threshold by local extrema.** Per 4 x 4 tile the minimum and maximum grey value, each
   widened over the 3 x 3 neighbouring tiles; a pixel is white above the midpoint of its
   tile's range, black below it, and *unknown* where the range is under ``min_contrast`` (flat
   regions take no side).
2. **Connected components** of equal value (union-find; white regions also join diagonally).
3. **Boundary clusters.** Every pair of neighbouring black and white pixels whose regions are
   both at least ``min_region_px`` large gives a boundary point half-way between them, with
   the direction from black to white; the points are grouped by the pair of regions they
   separate. A tag's outer edge is one cluster: its black border against the white around it.
   As in the C library, the scan starts on the second row: no pair runs along the top row or
   between it and the next (a tag cut by the top of the frame keeps only its sides there).
4. **Four lines per cluster.** The points are ordered by angle around the cluster's centre and
   the four corners are chosen among the peaks of a local line-fit error (the ends of straight
   runs): of every choice of four peaks, the one whose four straight segments fit best, each
   segment within ``max_line_mse`` and the sides at least ``min_angle_deg`` apart. The corners
   are where consecutive lines meet.

Only clusters with the black side inside are kept (dark tag on a light ground), and no quad
whose black region reaches the edge of the frame outside it (a tag cut by the frame whose fit
took the frame's edge for a side, with corners where the tag has none). Corners are in
OpenCV's pixel convention (the centre of the top-left pixel is ``(0, 0)``) and wind as
``cv2.aruco``'s (clockwise on the screen, the image ``y`` axis down); they are rough (about a
pixel) and meant for the edge refinement and the cell reading of :mod:`vanav.vision.detect`.
``decimate`` > 1 runs the search on the image shrunk by that factor (a box average), which is
faster and suits large tags; the corners are still given in full-resolution pixels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit

__all__ = ["find_quads", "Workspace"]

_TILE = 4
_UNKNOWN = 127


class Workspace:
    """The per-pixel buffers of one search, kept for the next frame of the same size (fresh
    ones cost more than the search's first steps: the first touch of every page). One per
    thread: :class:`~vanav.vision.TagDetector` holds its own."""

    def __init__(self):
        self.shape = None

    def buffers(self, shape):
        if self.shape != shape:
            n = shape[0] * shape[1]
            self.ternary = np.empty(shape, np.uint8)
            self.parent, self.size = np.empty(n, np.int32), np.empty(n, np.int32)
            self.shape = shape
        return self.ternary, self.parent, self.size


def threshold(gray: np.ndarray, min_contrast: int = 5, out: np.ndarray | None = None) -> np.ndarray:
    """The ternary image of step 1: 0 black, 255 white, 127 unknown (into ``out`` if given)."""
    img = np.ascontiguousarray(gray, dtype=np.uint8)
    h, w = img.shape
    if out is None:
        out = np.empty((h, w), np.uint8)
    if h < _TILE or w < _TILE:
        out[:] = _UNKNOWN
        return out
    _threshold(img, int(min_contrast), out)
    return out


@njit(cache=True)
def _threshold(img, min_contrast, out):
    h, w = img.shape
    th, tw = h // _TILE, w // _TILE
    lo = np.empty((th, tw), np.uint8)
    hi = np.empty((th, tw), np.uint8)
    cmin = np.empty(w, np.uint8)
    cmax = np.empty(w, np.uint8)
    for ty in range(th):  # each tile row: the column extremes over its rows, then over 4 columns
        y0 = ty * _TILE
        for x in range(w):
            cmin[x] = img[y0, x]
            cmax[x] = img[y0, x]
        for y in range(y0 + 1, y0 + _TILE):
            for x in range(w):
                v = img[y, x]
                cmin[x] = min(cmin[x], v)
                cmax[x] = max(cmax[x], v)
        for tx in range(tw):
            x0 = tx * _TILE
            a, b = cmin[x0], cmax[x0]
            for x in range(x0 + 1, x0 + _TILE):
                a = min(a, cmin[x])
                b = max(b, cmax[x])
            lo[ty, tx], hi[ty, tx] = a, b
    row = np.empty(w, np.int16)  # the cut of each pixel's tile along a row; -1: too flat
    for ty in range(th):
        for tx in range(tw):
            a, b = 255, 0
            for yy in range(max(ty - 1, 0), min(ty + 2, th)):
                for xx in range(max(tx - 1, 0), min(tx + 2, tw)):
                    a = min(a, lo[yy, xx])
                    b = max(b, hi[yy, xx])
            c = -1 if np.int16(b) - np.int16(a) < min_contrast else np.int16(a) + (np.int16(b) - np.int16(a)) // 2
            x1 = w if tx == tw - 1 else (tx + 1) * _TILE  # the last partial tiles take their neighbours' range
            for x in range(tx * _TILE, x1):
                row[x] = c
        y1 = h if ty == th - 1 else (ty + 1) * _TILE
        for y in range(ty * _TILE, y1):
            for x in range(w):
                c = row[x]
                out[y, x] = _UNKNOWN if c < 0 else (255 if np.int16(img[y, x]) > c else 0)


@njit(cache=True)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True)
def _union(parent, size, a, b):
    ra, rb = _find(parent, a), _find(parent, b)
    if ra != rb:
        if size[ra] < size[rb]:
            ra, rb = rb, ra
        parent[rb] = ra
        size[ra] += size[rb]


@njit(cache=True)
def _components(im, parent, size):
    """Step 2 (union-find over the known pixels only; their root in ``parent`` and the region's
    size at the root afterwards). A new pixel joins the region of its first equal neighbour
    directly; only where two of its neighbours' regions differ are they merged."""
    h, w = im.shape
    for y in range(h):
        for x in range(w):
            v = im[y, x]
            if v == _UNKNOWN:
                continue
            p = y * w + x
            r = -1
            if x > 0 and im[y, x - 1] == v:
                r = _find(parent, p - 1)
            if y > 0:
                if im[y - 1, x] == v:
                    q = _find(parent, p - w)
                    if r < 0:
                        r = q
                    elif q != r:
                        _union(parent, size, r, q)
                        r = _find(parent, r)
                if v == 255:  # white regions join diagonally too
                    if x > 0 and im[y - 1, x - 1] == v:
                        q = _find(parent, p - w - 1)
                        if r < 0:
                            r = q
                        elif q != r:
                            _union(parent, size, r, q)
                            r = _find(parent, r)
                    if x + 1 < w and im[y - 1, x + 1] == v:
                        q = _find(parent, p - w + 1)
                        if r < 0:
                            r = q
                        elif q != r:
                            _union(parent, size, r, q)
                            r = _find(parent, r)
            if r < 0:
                parent[p] = p
                size[p] = 1
            else:
                parent[p] = r
                size[r] += 1
    for y in range(h):
        for x in range(w):
            if im[y, x] != _UNKNOWN:
                p = y * w + x
                parent[p] = _find(parent, p)


@njit(cache=True)
def _boundary_points(im, parent, size, min_region, fill, key, px, py, gx, gy):
    """Step 3: count (``fill`` False) or write the boundary points; returns their number. A
    point's key is the pair of regions it separates. The pairs start from rows 1 to ``h - 2``
    and columns 1 to ``w - 2``, as the C library's (the top row's pairs, along the frame's edge
    where a tag is cut off, made the fit miss such tags that the C library finds)."""
    h, w = im.shape
    npix = np.int64(h) * w
    n = 0
    for y in range(1, h - 1):
        last = False  # the previous pixel's (1, 1) point is this one's (-1, 1): not twice
        for x in range(1, w - 1):
            v0 = im[y, x]
            if v0 == _UNKNOWN:
                last = False
                continue
            r0 = parent[y * w + x]
            if size[r0] < min_region:
                last = False
                continue
            now = False
            for k in range(4):
                if k == 0:
                    dx, dy = 1, 0
                elif k == 1:
                    dx, dy = 0, 1
                elif k == 2:
                    if last:
                        continue
                    dx, dy = -1, 1
                else:
                    dx, dy = 1, 1
                v1 = im[y + dy, x + dx]
                if v1 == _UNKNOWN or v1 == v0:
                    continue
                r1 = parent[(y + dy) * w + x + dx]
                if size[r1] < min_region:
                    continue
                if fill:
                    key[n] = (np.int64(r0) * npix + r1) if r0 < r1 else (np.int64(r1) * npix + r0)
                    px[n] = 2 * x + dx
                    py[n] = 2 * y + dy
                    s = 1 if v1 > v0 else -1  # towards white
                    gx[n] = s * dx
                    gy[n] = s * dy
                n += 1
                if k == 3:
                    now = True
            last = now
    return n


@njit(cache=True)
def _fit_line(m, n, i0, i1):
    """Total-least-squares line through the sorted points ``i0..i1`` (inclusive, wrapping) from
    the cumulative moments ``m`` (``n + 1`` rows: W, Wx, Wy, Wxx, Wxy, Wyy). Returns
    ``(cx, cy, ux, uy, err, mse)``: a point, the unit direction, the weighted mean squared
    distance ``mse`` and ``err``, that mean times the number of points."""
    if i0 <= i1:
        s = m[i1 + 1] - m[i0]
        npt = i1 - i0 + 1
    else:
        s = m[n] - m[i0] + m[i1 + 1]
        npt = n - i0 + i1 + 1
    W = s[0]
    if W <= 0.0:
        return 0.0, 0.0, 1.0, 0.0, 1e30, 1e30
    cx, cy = s[1] / W, s[2] / W
    cxx = s[3] / W - cx * cx
    cxy = s[4] / W - cx * cy
    cyy = s[5] / W - cy * cy
    tr, d = cxx + cyy, math.sqrt(max((cxx - cyy) ** 2 + 4.0 * cxy * cxy, 0.0))
    lam_small = max(0.5 * (tr - d), 0.0)
    th = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)  # the major axis
    return cx, cy, math.cos(th), math.sin(th), lam_small * npt, lam_small


@njit(cache=True)
def _line_err(m, n, i0, i1):
    """``err`` of :func:`_fit_line` alone (no direction)."""
    if i0 <= i1:
        npt = i1 - i0 + 1
        W = m[i1 + 1, 0] - m[i0, 0]
        sx, sy = m[i1 + 1, 1] - m[i0, 1], m[i1 + 1, 2] - m[i0, 2]
        sxx, sxy, syy = m[i1 + 1, 3] - m[i0, 3], m[i1 + 1, 4] - m[i0, 4], m[i1 + 1, 5] - m[i0, 5]
    else:
        npt = n - i0 + i1 + 1
        W = m[n, 0] - m[i0, 0] + m[i1 + 1, 0]
        sx, sy = m[n, 1] - m[i0, 1] + m[i1 + 1, 1], m[n, 2] - m[i0, 2] + m[i1 + 1, 2]
        sxx = m[n, 3] - m[i0, 3] + m[i1 + 1, 3]
        sxy = m[n, 4] - m[i0, 4] + m[i1 + 1, 4]
        syy = m[n, 5] - m[i0, 5] + m[i1 + 1, 5]
    if W <= 0.0:
        return 1e30
    cx, cy = sx / W, sy / W
    cxx, cxy, cyy = sxx / W - cx * cx, sxy / W - cx * cy, syy / W - cy * cy
    lam = 0.5 * (cxx + cyy - math.sqrt(max((cxx - cyy) ** 2 + 4.0 * cxy * cxy, 0.0)))
    return max(lam, 0.0) * npt


@njit(cache=True)
def _fit_quad(xs, ys, gxs, gys, img, min_side, max_mse, cos_crit, quad):
    """Step 4 for one cluster (half-pixel coordinates); True and ``quad`` (4 x 2, pixels) when
    four straight sides fit."""
    n = xs.size
    xmin, xmax, ymin, ymax = xs.min(), xs.max(), ys.min(), ys.max()
    if (xmax - xmin) < 2 * min_side or (ymax - ymin) < 2 * min_side:
        return False
    if n > 4 * ((xmax - xmin) + (ymax - ymin)):  # more points than four straight sides have: ragged
        return False
    hh, ww = img.shape

    cx = 0.5 * (xmin + xmax) + 0.05118
    cy = 0.5 * (ymin + ymax) - 0.028581
    dot = 0.0
    for i in range(n):
        dot += (xs[i] - cx) * gxs[i] + (ys[i] - cy) * gys[i]
    if dot <= 0.0:  # the white side inside: a light quad on dark, or the inner edge of a border
        return False
    ang = np.empty(n)
    for i in range(n):
        ang[i] = math.atan2(ys[i] - cy, xs[i] - cx)
    order = np.argsort(ang)
    m = np.zeros((n + 1, 6))
    for j in range(n):
        i = order[j]
        x, y = 0.5 * xs[i], 0.5 * ys[i]
        ix = min(max(int(x + 0.5), 1), ww - 2)
        iy = min(max(int(y + 0.5), 1), hh - 2)
        ddx = float(img[iy, ix + 1]) - float(img[iy, ix - 1])
        ddy = float(img[iy + 1, ix]) - float(img[iy - 1, ix])
        W = math.sqrt(ddx * ddx + ddy * ddy) + 1.0
        m[j + 1, 0] = m[j, 0] + W
        m[j + 1, 1] = m[j, 1] + W * x
        m[j + 1, 2] = m[j, 2] + W * y
        m[j + 1, 3] = m[j, 3] + W * x * x
        m[j + 1, 4] = m[j, 4] + W * x * y
        m[j + 1, 5] = m[j, 5] + W * y * y
    ksz = min(20, n // 12)
    if ksz < 2:
        return False
    err = np.empty(n)
    for i in range(n):
        err[i] = _line_err(m, n, (i - ksz) % n, (i + ksz) % n)
    sm = np.empty(n)  # a Gaussian of sigma 1 point, circular
    g0, g1, g2, g3 = 0.3990, 0.2420, 0.0540, 0.0044
    for i in range(n):
        sm[i] = (g0 * err[i] + g1 * (err[(i - 1) % n] + err[(i + 1) % n]) + g2 * (err[(i - 2) % n] + err[(i + 2) % n])
                 + g3 * (err[(i - 3) % n] + err[(i + 3) % n]))
    peaks = np.empty(n, np.int64)
    npk = 0
    for i in range(n):
        if sm[i] > sm[(i - 1) % n] and sm[i] >= sm[(i + 1) % n]:
            peaks[npk] = i
            npk += 1
    if npk < 4:
        return False
    if npk > 10:  # the ten largest, in order around the cluster
        big = np.argsort(-sm[peaks[:npk]])[:10]
        peaks = np.sort(peaks[:npk][big])
        npk = 10
    best = 1e30
    b0 = b1 = b2 = b3 = -1
    for a0 in range(npk - 3):
        i0 = peaks[a0]
        for a1 in range(a0 + 1, npk - 2):
            i1 = peaks[a1]
            l01 = _fit_line(m, n, i0, i1)
            if l01[5] > max_mse:
                continue
            for a2 in range(a1 + 1, npk - 1):
                i2 = peaks[a2]
                l12 = _fit_line(m, n, i1, i2)
                if l12[5] > max_mse or abs(l01[2] * l12[2] + l01[3] * l12[3]) > cos_crit:
                    continue
                for a3 in range(a2 + 1, npk):
                    i3 = peaks[a3]
                    l23 = _fit_line(m, n, i2, i3)
                    if l23[5] > max_mse:
                        continue
                    l30 = _fit_line(m, n, i3, i0)
                    if l30[5] > max_mse:
                        continue
                    e = l01[4] + l12[4] + l23[4] + l30[4]
                    if e < best:
                        best, b0, b1, b2, b3 = e, i0, i1, i2, i3
    if b0 < 0 or best / n >= max_mse:
        return False
    idx = (b0, b1, b2, b3)
    lines = np.empty((4, 4))
    for k in range(4):
        ln = _fit_line(m, n, idx[k], idx[(k + 1) % 4])
        lines[k, 0], lines[k, 1], lines[k, 2], lines[k, 3] = ln[0], ln[1], ln[2], ln[3]
    for k in range(4):  # corner k + 1 where side k meets side k + 1
        a, b = lines[k], lines[(k + 1) % 4]
        det = a[2] * (-b[3]) - a[3] * (-b[2])
        if abs(det) < 1e-9:
            return False
        rx, ry = b[0] - a[0], b[1] - a[1]
        s = (rx * (-b[3]) - ry * (-b[2])) / det
        quad[(k + 1) % 4, 0] = a[0] + s * a[2]
        quad[(k + 1) % 4, 1] = a[1] + s * a[3]
    area = 0.0
    for k in range(4):  # convex, wound as the points are (angle increasing), sides long enough
        x0, y0 = quad[k, 0], quad[k, 1]
        x1, y1 = quad[(k + 1) % 4, 0], quad[(k + 1) % 4, 1]
        x2, y2 = quad[(k + 2) % 4, 0], quad[(k + 2) % 4, 1]
        ax, ay, bx, by = x1 - x0, y1 - y0, x2 - x1, y2 - y1
        if ax * by - ay * bx <= 0.0:
            return False
        if abs(ax * bx + ay * by) > cos_crit * math.hypot(ax, ay) * math.hypot(bx, by):
            return False
        if math.hypot(x1 - x0, y1 - y0) < min_side:
            return False
        area += x0 * y1 - x1 * y0
    if 0.5 * area < min_side * min_side:
        return False
    return True


@njit(cache=True)
def _quads(key_sorted, order, px, py, gx, gy, img, im_flat, min_points, max_points, min_side, max_mse, cos_crit):
    n = key_sorted.size
    npix = im_flat.size
    out = np.empty((max(16, n // 64), 4, 2))
    black = np.empty(out.shape[0], np.int64)
    nq = 0
    quad = np.empty((4, 2))
    a = 0
    while a < n:
        b = a + 1
        while b < n and key_sorted[b] == key_sorted[a]:
            b += 1
        sz = b - a
        r0, r1 = key_sorted[a] // npix, key_sorted[a] % npix
        if min_points <= sz <= max_points:
            sel = order[a:b]
            if _fit_quad(px[sel].astype(np.float64), py[sel].astype(np.float64), gx[sel].astype(np.float64),
                         gy[sel].astype(np.float64), img, min_side, max_mse, cos_crit, quad):
                if nq == out.shape[0]:
                    grown = np.empty((2 * nq, 4, 2))
                    grown[:nq] = out
                    out = grown
                    g2 = np.empty(2 * nq, np.int64)
                    g2[:nq] = black
                    black = g2
                out[nq] = quad
                black[nq] = r0 if im_flat[r0] == 0 else r1
                nq += 1
        a = b
    return out[:nq], black[:nq]


def find_quads(gray: np.ndarray, decimate: int = 1, min_side_px: float = 8.0, min_contrast: int = 15,
               min_region_px: int = 25, max_line_mse: float = 10.0, min_angle_deg: float = 10.0,
               workspace: Workspace | None = None) -> np.ndarray:
    """Candidate quads (``(k, 4, 2)``, full-resolution pixels, see the module doc) in an 8-bit
    grey image. ``min_side_px`` is in full-resolution pixels; ``workspace`` (a
    :class:`Workspace`) keeps the buffers for the next call."""
    img = np.asarray(gray)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"find_quads: expected a 2-D 8-bit grey image, got {img.dtype} of shape {img.shape}")
    img = np.ascontiguousarray(img)
    d = max(1, int(decimate))
    work = img if d == 1 else cv2.resize(img, (img.shape[1] // d, img.shape[0] // d), interpolation=cv2.INTER_AREA)
    h, w = work.shape
    if h < 3 * _TILE or w < 3 * _TILE:
        return np.empty((0, 4, 2))
    im, parent, size = (workspace or Workspace()).buffers((h, w))
    threshold(work, min_contrast, out=im)
    _components(im, parent, size)
    e = np.empty(0, np.int64)
    e32 = np.empty(0, np.int32)
    e8 = np.empty(0, np.int8)
    n = _boundary_points(im, parent, size, min_region_px, False, e, e32, e32, e8, e8)
    key = np.empty(n, np.int64)
    px, py = np.empty(n, np.int32), np.empty(n, np.int32)
    gx, gy = np.empty(n, np.int8), np.empty(n, np.int8)
    _boundary_points(im, parent, size, min_region_px, True, key, px, py, gx, gy)
    order = np.argsort(key)
    side = min_side_px / d
    q, black = _quads(key[order], order, px, py, gx, gy, work, im.ravel(), 4 * int(side), 4 * (2 * w + 2 * h), side, max_line_mse,
               math.cos(math.radians(min_angle_deg)))
    q = q[_inside_the_frame(q, black, im, parent)]
    if d > 1:
        q = q * d + 0.5 * (d - 1)
    return q


def _inside_the_frame(q: np.ndarray, black: np.ndarray, im: np.ndarray, parent: np.ndarray, slack: float = 2.0) -> np.ndarray:
    """Which quads hold every pixel of the frame's edge that their black region reaches (within
    ``slack`` px: the 2 px a corner may lie beyond the image for the measurement layer,
    :func:`vanav.models.tags.off_image`). A tag cut by the frame, whose fit took the frame's edge for a side, leaves its
    black border outside the quad there; a tag whose corner only touches the edge, or whose
    corner the fit put beyond it, keeps it inside."""
    h, w = im.shape
    ys = np.concatenate([np.arange(h), np.arange(h), np.zeros(w, int), np.full(w, h - 1)])
    xs = np.concatenate([np.zeros(h, int), np.full(h, w - 1), np.arange(w), np.arange(w)])
    known = im[ys, xs] != _UNKNOWN
    ys, xs = ys[known], xs[known]
    roots = parent[ys * w + xs]
    keep = np.ones(len(q), bool)
    for k in np.flatnonzero(np.isin(black, roots)):
        pts = np.column_stack([xs, ys])[roots == black[k]].astype(float)
        c = q[k]
        e = np.roll(c, -1, axis=0) - c
        nrm = np.hypot(e[:, 0], e[:, 1])
        # signed distance inside each side (the corners wind clockwise on the screen: inside is to the right)
        dist = (e[None, :, 0] * (pts[:, None, 1] - c[None, :, 1]) - e[None, :, 1] * (pts[:, None, 0] - c[None, :, 0])) / nrm
        keep[k] = bool(np.all(dist >= -slack))
    return keep
