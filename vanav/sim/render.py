"""Camera frames of the dockside tag bundles, rendered from the true camera pose.

The left ZED 2i camera of the suite (image size, pinhole intrinsics, radial-tangential
distortion): each tag -- its 36h11 code from OpenCV's dictionary, the black square of side
``size_m`` inside a one-cell white margin -- is warped by the homography of its true pose onto a
quay wall background (mottled concrete above dark water), in an ideal pinhole image that is then
distorted through the inverse of the lens model (``cv2.remap``). Then lighting (a slowly changing
gain and offset, vignetting), blur (a Gaussian of about half a pixel plus the motion of the
exposure time) and sensor noise. Nothing decides readability but the pixels: beyond about 20-25 m a
tag's cells are a pixel or two wide and the detector stops reading it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vanav.io.atomic import atomic_write
from vanav.models import TagSite
from vanav.sim.scenarios import get_scenario, scenario_trajectory
from vanav.vision.bundle import BundleLayout

__all__ = ["FrameRenderer", "RenderSettings"]


@dataclass(frozen=True)
class RenderSettings:
    noise_sigma: float = 2.0  # gray levels
    blur_sigma_px: float = 0.6
    exposure_s: float = 0.004  # motion blur from the angular rate over the exposure
    gain_range: tuple = (0.75, 1.15)
    tag_texture_px: int = 400  # resolution of each tag's texture (white margin included)


class FrameRenderer:
    """Render grayscale frames (uint8, ``image_size``) of the bundle seen from a camera pose."""

    def __init__(self, suite, seed: int = 0, settings: RenderSettings | None = None, camera: int = 0):
        self.cam, self.tags = suite.cameras[camera], suite.tags
        self.st = settings or RenderSettings()
        self.layouts = [BundleLayout.from_config(self.tags, b) for b in range(len(self.tags.bundles))]
        self.models = TagSite.from_suite(suite).by_camera[camera]  # every bundle through this camera
        self.layout, self.model = self.layouts[0], self.models[0]
        self.W, self.H = (int(v) for v in self.cam.image_size)
        self.K = self.cam.K
        self.dist = np.asarray(self.cam.distortion, dtype=float)
        self.rng = np.random.default_rng(seed)
        self._textures = {i: self._texture(i) for lay in self.layouts for i in lay.ids}
        self._background = self._make_background()
        self._maps = None
        if np.any(self.dist != 0.0):
            self._maps = self._distortion_maps()

    # -- fixed parts ---------------------------------------------------------------------------
    def _texture(self, tag_id: int) -> np.ndarray:
        n = self.st.tag_texture_px
        cell = n // 10
        dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        code = cv2.aruco.generateImageMarker(dic, tag_id, 8 * cell)  # black square with its 6x6 bits
        # OpenCV draws the code turned by 180 deg against the AprilTag library's tag frame (x right,
        # y down on the printed tag): the corner OpenCV calls top-left is AprilTag's corner 1, which
        # apriltag_pose places at (+s/2, +s/2) -- the printed tag's bottom right. Turned, the texture
        # is the tag as printed from the official images (checked on real images: the corner order
        # of vanav.vision equals the AprilTag C library's).
        code = cv2.rotate(code, cv2.ROTATE_180)
        tex = np.full((10 * cell, 10 * cell), 255, np.uint8)
        tex[cell:9 * cell, cell:9 * cell] = code
        return tex

    def _make_background(self) -> np.ndarray:
        rng = np.random.default_rng(12345)
        small = rng.normal(0.0, 1.0, (self.H // 16 + 2, self.W // 16 + 2)).astype(np.float32)
        mottled = cv2.resize(cv2.GaussianBlur(small, (0, 0), 1.5), (self.W, self.H), interpolation=cv2.INTER_CUBIC)
        y = np.linspace(0.0, 1.0, self.H, dtype=np.float32)[:, None]
        wall = 120.0 + 18.0 * mottled
        water = 55.0 + 10.0 * mottled
        horizon = 0.62 + 0.03 * np.sin(np.linspace(0, 6, self.W, dtype=np.float32))[None, :]
        bg = np.where(y < horizon, wall, water)
        return bg.astype(np.float32)

    def _distortion_maps(self):
        """For every output (distorted) pixel, where it comes from in the ideal pinhole image."""
        u, v = np.meshgrid(np.arange(self.W, dtype=np.float32), np.arange(self.H, dtype=np.float32))
        pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        und = cv2.undistortPoints(pts, self.K, self.dist, P=self.K).reshape(self.H, self.W, 2)
        return und[..., 0].astype(np.float32), und[..., 1].astype(np.float32)

    # -- one frame -------------------------------------------------------------------------------
    def render(self, R_ct: np.ndarray, t_ct: np.ndarray, w_cam: np.ndarray | None = None,
               gain: float | None = None) -> np.ndarray:
        """The frame seen by a camera at ``t_ct`` with orientation ``R_ct`` in the frame of bundle
        0 (``T_cam^tag``); ``w_cam`` its angular rate [rad/s] (motion blur)."""
        return self._render([(self.layout, R_ct, t_ct)], w_cam, gain)

    def _render(self, views, w_cam, gain) -> np.ndarray:
        """The frame with the tags of every ``(layout, R_ct, t_ct)`` of ``views`` drawn."""
        img = self._background.copy()
        for layout, R_ct, t_ct in views:
            self._draw_bundle(img, layout, R_ct, t_ct)
        return self._finish(img, w_cam, gain)

    def _draw_bundle(self, img, layout, R_ct, t_ct) -> None:
        R_tc = R_ct.T
        t_tc = -R_ct.T @ np.asarray(t_ct, dtype=float)
        for tid, c in layout.centres.items():
            tex_full = self._textures[tid]
            quad = layout.object_points(tid, layout.size_m * 10.0 / 8.0)  # the white margin included
            cam_pts = quad @ R_tc.T + t_tc
            if np.any(cam_pts[:, 2] < 0.3):
                continue
            # facing the camera? (the tag's normal, its -z, must point at the camera)
            if (R_tc @ layout.rotation(tid) @ np.array([0.0, 0.0, -1.0])) @ (-(R_tc @ c + t_tc)) <= 0.0:
                continue
            px = (cam_pts[:, :2] / cam_pts[:, 2:3]) * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
            x0, y0 = np.floor(px.min(axis=0)).astype(int) - 2
            x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 2
            if x1 < 0 or y1 < 0 or x0 >= self.W or y0 >= self.H:
                continue
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x1, self.W), min(y1, self.H)
            if x1 - x0 < 2 or y1 - y0 < 2:
                continue
            # a texture about twice the tag's size on screen (area-averaged): no aliasing when far
            side = float(np.max(np.linalg.norm(np.diff(np.vstack([px, px[:1]]), axis=0), axis=1)))
            m = int(np.clip(2.0 * side, 20, tex_full.shape[0]))
            tex = tex_full if m >= tex_full.shape[0] else cv2.resize(tex_full, (m, m), interpolation=cv2.INTER_AREA)
            e = tex.shape[0] - 0.5  # the texture's outer edge (pixel centres at integers)
            src = np.array([[-0.5, e], [e, e], [e, -0.5], [-0.5, -0.5]], np.float32)  # AprilTag corner order
            Hm = cv2.getPerspectiveTransform(src, (px - [x0, y0]).astype(np.float32))
            patch = cv2.warpPerspective(tex.astype(np.float32), Hm, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                        borderValue=-1.0)
            mask = cv2.warpPerspective(np.ones_like(tex, np.float32), Hm, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                       borderValue=0.0)
            region = img[y0:y1, x0:x1]
            shade = 0.85 + 0.15 * max(0.0, float(-(R_tc @ layout.rotation(tid) @ np.array([0.0, 0.0, 1.0]))[2]))
            region[:] = region * (1.0 - mask) + np.maximum(patch, 0.0) * shade * mask

    def _finish(self, img, w_cam, gain) -> np.ndarray:
        """Lens distortion, lighting, blur and noise."""
        st = self.st
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        g = gain if gain is not None else float(self.rng.uniform(*st.gain_range))
        yy, xx = np.ogrid[:self.H, :self.W]
        r2 = ((xx - self.W / 2) / (self.W / 2)) ** 2 + ((yy - self.H / 2) / (self.H / 2)) ** 2
        img *= (g * (1.0 - 0.12 * r2)).astype(np.float32)
        s = st.blur_sigma_px
        if w_cam is not None:
            s = math.hypot(s, float(np.linalg.norm(np.asarray(w_cam)[:2])) * st.exposure_s * self.K[0, 0] / 2.0)
        if s > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), s)
        noise = np.empty_like(img)
        cv2.setRNGSeed(int(self.rng.integers(2**31 - 1)))  # OpenCV's generator, reproducible per renderer
        cv2.randn(noise, 0.0, st.noise_sigma)
        img += noise
        return np.clip(img, 0, 255).astype(np.uint8)

    def frame_at(self, p_n: np.ndarray, R_bn: np.ndarray, w_b: np.ndarray | None = None, gain=None) -> np.ndarray:
        """The frame for a body pose in NED, with every bundle of the suite in it (eq. (1) gives
        the camera pose in each bundle's frame)."""
        views = [(layout, *model.camera_pose(p_n, R_bn)) for layout, model in zip(self.layouts, self.models)]
        w_cam = None
        if w_b is not None:
            w_cam = self.model.R_b_cam @ np.asarray(w_b)  # body -> camera
        return self._render(views, w_cam, gain)


def mission_frames(scenario: str, suite, t_start: float = 0.0, t_end: float | None = None, seed: int = 0,
                   settings: RenderSettings | None = None, progress: bool = False, camera: int = 0):
    """``(t, frame)`` of camera number ``camera`` at its rate, ``(k + 0.5) / rate_hz``, between
    ``t_start`` and ``t_end``."""
    sc = get_scenario(scenario)
    t_end = sc.duration if t_end is None else min(t_end, sc.duration)
    rate = suite.cameras[camera].rate_hz
    ks = np.arange(int(math.ceil(t_start * rate - 0.5)), int(math.floor(t_end * rate - 0.5)) + 1)
    times = (ks + 0.5) / rate
    truth = scenario_trajectory(scenario, suite).sample(times)
    r = FrameRenderer(suite, seed + 7919 * camera, settings, camera)
    it = range(times.size)
    if progress:
        it = tqdm(it, desc=f"rendering {suite.cameras[camera].name}", unit="frame")
    for i in it:
        yield float(times[i]), r.frame_at(truth.p[i], truth.R[i], truth.w_b[i])


def render_mission(scenario: str, suite, folder, t_start: float = 0.0, t_end: float | None = None, seed: int = 0,
                   settings: RenderSettings | None = None, progress: bool = False, every: int = 1, camera: int = 0):
    """Render the frames of camera number ``camera`` (the first: the ZED's left) of a simulated
    mission at its rate into ``folder`` (PNG files and ``index.csv`` with ``t,file``); returns the
    number of frames written.

    Frames fall on ``(k + 0.5) / rate_hz`` (the simulator's camera schedule, without its jitter
    and drops); each is written atomically, the index last, so an interrupted run leaves no index
    that names a missing frame."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, (t, img) in enumerate(mission_frames(scenario, suite, t_start, t_end, seed, settings, progress, camera)):
        if i % max(1, every):
            continue
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        name = f"frame_{int(round(t * suite.cameras[camera].rate_hz - 0.5)):06d}.png"
        with atomic_write(out / name, "wb") as fh:
            fh.write(buf.tobytes())
        rows.append((t, name))
    with atomic_write(out / "index.csv", "w", encoding="utf-8", newline="\n") as fh:
        fh.write("t,file\n" + "".join(f"{t!r},{n}\n" for t, n in rows))
    return len(rows)
