"""The quad finder of the AprilTag library's kind (vanav.vision.quads), on images whose quads are
known exactly: a dark square drawn at sub-pixel corners, its light negative, noise alone."""

import cv2
import numpy as np
import pytest

from vanav.vision import TagDetector
from vanav.vision.quads import find_quads, threshold

SHIFT = 4  # cv2.fillPoly's fractional bits


def _square(centre, side, angle_deg, size=(480, 640), dark=40, light=210, blur=1.0):
    """A filled square with sub-pixel corners (OpenCV's pixel convention), blurred; the corners
    in cv2.aruco's winding (clockwise on the screen)."""
    a = np.radians(angle_deg)
    u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    c = np.array(centre, float)
    corners = np.array([c - u * side / 2 - v * side / 2, c + u * side / 2 - v * side / 2,
                        c + u * side / 2 + v * side / 2, c - u * side / 2 + v * side / 2])
    hi = 8  # drawn 8x larger, then averaged down: the area of each pixel inside the square
    big = np.full((size[0] * hi, size[1] * hi), float(light), np.float32)
    pts = np.round(((corners + 0.5) * hi - 0.5) * (1 << SHIFT)).astype(np.int32)
    cv2.fillPoly(big, [pts], float(dark), lineType=cv2.LINE_8, shift=SHIFT)
    img = cv2.resize(big, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    return np.clip(img, 0, 255).astype(np.uint8), corners


def _match(quad, corners):
    """The largest distance between the quad's corners and the true ones, over the four cyclic
    shifts of the same winding (the starting corner is the finder's choice)."""
    return min(np.max(np.linalg.norm(np.roll(quad, k, axis=0) - corners, axis=1)) for k in range(4))


@pytest.mark.parametrize("angle", [0.0, 17.0, 38.0, 62.0])
def test_a_dark_square_gives_one_quad_at_its_corners(angle):
    img, corners = _square((300.3, 241.7), 90.0, angle)
    q = find_quads(img)
    assert len(q) == 1
    # rough corners, for the edge refinement to finish: within a pixel
    assert _match(q[0], corners) < 1.0, (q[0], corners)
    # wound as cv2.aruco winds its candidates: clockwise on the screen (y down), positive area
    x, y = q[0][:, 0], q[0][:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(90.0**2, rel=0.03)


def test_decimated_search_reports_full_resolution_corners():
    img, corners = _square((301.0, 240.0), 120.0, 25.0, blur=1.5)
    q = find_quads(img, decimate=2)
    assert len(q) == 1 and _match(q[0], corners) < 2.0, (q, corners)


def test_a_light_square_on_dark_is_not_a_tag():
    img, _ = _square((300.0, 240.0), 90.0, 20.0, dark=210, light=40)
    # the square's border runs the other way (white inside): an AprilTag's black border is dark
    # inside; the frame of the image around it is no quad either
    assert len(find_quads(img)) == 0


def test_noise_and_flat_regions_give_nothing():
    rng = np.random.default_rng(5)
    for sigma in (2.0, 4.0, 8.0):
        img = np.clip(128 + sigma * rng.standard_normal((480, 640)), 0, 255).astype(np.uint8)
        if sigma == 2.0:  # the local range (12 x 12 px) stays under the contrast asked for: no side taken
            assert np.mean(threshold(img, 15) == 127) > 0.95
        # speckle rarely has four straight sides, and what it has reads as no tag
        assert len(find_quads(img)) <= 3, sigma
        assert TagDetector().detect(img) == [], sigma
    assert len(find_quads(np.zeros((5, 5), np.uint8))) == 0  # smaller than three tiles


def test_quads_too_small_or_too_thin_are_left_out():
    small, _ = _square((300.0, 240.0), 6.0, 10.0, blur=0.5)
    assert len(find_quads(small, min_side_px=8.0)) == 0
    # a long thin bar: its short sides are under the minimum side
    img = np.full((480, 640), 210, np.uint8)
    img[200:205, 100:500] = 40
    assert len(find_quads(img, min_side_px=8.0)) == 0


def test_the_regions_are_opencvs_connected_components():
    """Step 2 against an independent labelling: OpenCV's, black 4-connected, white 8-connected,
    on a random ternary image (speckle, so that regions merge in every possible way)."""
    from vanav.vision.quads import _components

    rng = np.random.default_rng(9)
    im = rng.choice(np.array([0, 127, 255], np.uint8), size=(120, 160), p=[0.4, 0.2, 0.4])
    parent = np.empty(im.size, np.int32)
    size = np.empty(im.size, np.int32)
    _components(im, parent, size)
    roots = parent.reshape(im.shape)
    for value, conn in ((0, 4), (255, 8)):
        n, lab = cv2.connectedComponents((im == value).view(np.uint8), connectivity=conn, ltype=cv2.CV_32S)
        mine = roots[im == value]
        assert len(np.unique(mine)) == n - 1
        # the same partition: each OpenCV label maps to one root and back
        pairs = np.unique(np.column_stack([lab[im == value], mine]), axis=0)
        assert len(pairs) == n - 1
        assert sorted(size[np.unique(mine)]) == sorted(np.bincount(lab[im == value])[1:])


def test_the_threshold_is_the_local_extrema_midpoint():
    """Step 1 against its definition written with OpenCV's morphology: per 4 x 4 tile the
    minimum and maximum, widened over the 3 x 3 neighbouring tiles; white above the midpoint,
    black at or below it, unknown where the range is under the contrast; the last partial
    tiles take their neighbours' range."""
    rng = np.random.default_rng(4)
    img = cv2.GaussianBlur(rng.integers(0, 256, (123, 457)).astype(np.uint8), (0, 0), 2.0)
    img[:, :200] = 128 + (img[:, :200].astype(int) - 128) // 6  # a low-contrast half
    h, w = img.shape
    th, tw = h // 4, w // 4
    tiles = img[: th * 4, : tw * 4].reshape(th, 4, tw, 4)
    k = np.ones((3, 3), np.uint8)
    lo = cv2.erode(np.ascontiguousarray(tiles.min(axis=(1, 3))), k, borderType=cv2.BORDER_REPLICATE).astype(int)
    hi = cv2.dilate(np.ascontiguousarray(tiles.max(axis=(1, 3))), k, borderType=cv2.BORDER_REPLICATE).astype(int)
    ry, rx = np.minimum(np.arange(h) // 4, th - 1), np.minimum(np.arange(w) // 4, tw - 1)
    lo, hi = lo[ry][:, rx], hi[ry][:, rx]
    for contrast in (5, 15, 40):
        want = np.where(img.astype(int) > lo + (hi - lo) // 2, 255, 0).astype(np.uint8)
        want[hi - lo < contrast] = 127
        got = threshold(img, contrast)
        assert np.array_equal(got, want), contrast
        assert 0.0 < np.mean(got == 127) < 1.0, contrast  # both kinds of tile in the test


def test_a_square_cut_by_the_frame_is_not_a_quad():
    # the frame's edge would stand in for its fourth side, with corners where the square has none
    img, corners = _square((630.0, 240.0), 90.0, 12.0)
    assert corners[:, 0].max() > 640 and len(find_quads(img)) == 0
    img, _ = _square((560.0, 240.0), 90.0, 12.0)  # fully inside, a few pixels from the edge
    assert len(find_quads(img)) == 1



def _polygon(corners, size=(480, 640), dark=40, light=210, blur=1.0):
    """A filled quadrilateral of any sub-pixel corners, drawn as :func:`_square` draws."""
    hi = 8
    big = np.full((size[0] * hi, size[1] * hi), float(light), np.float32)
    pts = np.round(((np.asarray(corners) + 0.5) * hi - 0.5) * (1 << SHIFT)).astype(np.int32)
    cv2.fillPoly(big, [pts], float(dark), lineType=cv2.LINE_8, shift=SHIFT)
    img = cv2.resize(big, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return np.clip(cv2.GaussianBlur(img, (0, 0), blur), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("edge", ["top", "bottom", "left", "right"])
@pytest.mark.parametrize("cut", [24.0, 32.0])
def test_a_slanted_quad_whose_corner_the_frame_cuts_off_is_found_with_that_corner(edge, cut):
    # a tag seen at a steep slant (90 x 500 px, as amarburg's oblique tag 45), its sharp corner
    # ``cut`` px beyond the frame: the parts of its four sides in view fit four lines, which meet
    # there (the C library finds such tags this way; where the cut leaves too little of the two
    # sides that meet beyond it, 4-20 px here, neither finds them); the same at every edge
    c = np.array([[336.0, 0.0], [393.0, 260.0], [372.0, 505.0], [301.0, 244.0]])
    c[:, 1] -= cut
    size = (480, 640)
    if edge == "bottom":
        c[:, 1] = 479.0 - c[:, 1]
        c = c[::-1]
    if edge in ("left", "right"):
        c, size = c[:, ::-1][::-1].copy(), (640, 480)
    if edge == "right":
        c[:, 0] = 479.0 - c[:, 0]
        c = c[::-1]
    q = find_quads(_polygon(c, size))
    assert len(q) == 1
    assert _match(q[0], c) < 1.6, (q[0], c)  # 0.3-0.6 px at 24, 1.2-1.6 px at 32 (the corner beyond)
