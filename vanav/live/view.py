"""The operator's live view: a Foxglove WebSocket server (``foxglove-sdk``) that Foxglove opens
at ``ws://HOST:PORT``.

Topics (Foxglove's own schemas, frame ``ned``; a ``map`` -> ``ned`` transform lets the 3D panel
show it in ENU):

* ``/vanav/mekf/pose`` (``PoseInFrame``) and ``/vanav/mekf/track`` (``PosesInFrame``, the last
  ``track_s`` seconds), ``/vanav/mekf/uncertainty`` (``SceneUpdate``: the 3-sigma horizontal
  position ellipsoid), ``/vanav/tags`` (``SceneUpdate``: the bundle's tags in NED);
* ``/vanav/fixed_lag/pose`` and ``/vanav/fixed_lag/track``: the fixed-lag smoother's keyframes,
  when it runs alongside (``--backends mekf,fixed-lag``);
* ``/vanav/health`` (JSON: per-source messages, stale, rejected, late, clock faults, the mode).
"""

from __future__ import annotations

import math

import numpy as np

from vanav.errors import InputError

__all__ = ["LiveView"]


class LiveView:
    """Publishes the estimate to Foxglove at ``rate_hz`` (of the IMU clock)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, rate_hz: float = 10.0, track_s: float = 120.0,
                 tags=None):
        try:
            import foxglove
            from foxglove import messages as M
        except ImportError as exc:  # pragma: no cover - a declared dependency
            raise InputError(f"--foxglove: the foxglove-sdk package is missing ({exc})") from None
        self.M = M
        self.fg = foxglove
        try:
            self.server = foxglove.start_server(name="vanav", host=host, port=port)
        except Exception as exc:
            raise InputError(f"--foxglove {host}:{port}: cannot serve there ({exc})") from None
        self.port = self.server.port
        self.address = f"ws://{host}:{self.port}"
        self.rate_hz = rate_hz
        self.track: list = []
        self._tracks: dict = {}  # other backends' tracks
        self.track_n = max(2, int(track_s * rate_hz))
        self._next = -math.inf
        self._tags = tags
        self._tags_sent = False
        self.published = 0

    def _ts(self, ns: int):
        return self.M.Timestamp(sec=ns // 10**9, nsec=ns % 10**9)

    def _pose(self, p, q):
        M = self.M
        return M.Pose(position=M.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                      orientation=M.Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))

    def publish(self, t: float, ns: int, x: np.ndarray, P: np.ndarray, health: dict | None = None) -> None:
        if t < self._next:
            return
        self._next = t + 1.0 / self.rate_hz - 1e-9
        M, fg = self.M, self.fg
        ts = self._ts(ns)
        pose = self._pose(x[0:3], x[9:13])
        fg.log("/vanav/mekf/pose", M.PoseInFrame(timestamp=ts, frame_id="ned", pose=pose), log_time=ns)
        self.track.append(pose)
        del self.track[:-self.track_n]
        fg.log("/vanav/mekf/track", M.PosesInFrame(timestamp=ts, frame_id="ned", poses=list(self.track)), log_time=ns)
        # the 3-sigma ellipse of the horizontal position: axes and orientation from the NE block
        w, V = np.linalg.eigh(P[0:2, 0:2])
        yaw = math.atan2(V[1, 1], V[0, 1])
        half = 0.5 * yaw
        ell = M.SpherePrimitive(pose=M.Pose(position=M.Vector3(x=float(x[0]), y=float(x[1]), z=float(x[2])),
                                            orientation=M.Quaternion(z=math.sin(half), w=math.cos(half))),
                                size=M.Vector3(x=6 * math.sqrt(max(w[1], 0.0)), y=6 * math.sqrt(max(w[0], 0.0)),
                                               z=6 * math.sqrt(max(P[2, 2], 0.0))),
                                color=M.Color(r=0.1, g=0.5, b=1.0, a=0.35))
        fg.log("/vanav/mekf/uncertainty", M.SceneUpdate(entities=[M.SceneEntity(timestamp=ts, frame_id="ned",
                                                                                id="3-sigma", spheres=[ell])]),
               log_time=ns)
        fg.log("/tf", M.FrameTransform(timestamp=ts, parent_frame_id="map", child_frame_id="ned",
                                       translation=M.Vector3(), rotation=M.Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5),
                                                                                     z=0.0, w=0.0)), log_time=ns)
        if health is not None:
            fg.log("/vanav/health", health, log_time=ns)
        if self._tags is not None and not self._tags_sent:
            from vanav.geometry import rot_to_quat

            cubes = []
            for bundle in self._tags.bundles:
                qt = rot_to_quat(bundle.R_tag_n)
                orient = M.Quaternion(w=float(qt[0]), x=float(qt[1]), y=float(qt[2]), z=float(qt[3]))
                for p in bundle.tag_positions_n().values():
                    pos = M.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                    cubes.append(M.CubePrimitive(pose=M.Pose(position=pos, orientation=orient),
                                                 size=M.Vector3(x=bundle.size_m, y=bundle.size_m, z=0.02),
                                                 color=M.Color(r=1.0, g=0.2, b=0.2, a=0.9)))
            fg.log("/vanav/tags", M.SceneUpdate(entities=[M.SceneEntity(timestamp=ts, frame_id="ned", id="tags",
                                                                        cubes=cubes)]), log_time=ns)
            self._tags_sent = True
        self.published += 1

    def publish_backend(self, name: str, ns: int, x: np.ndarray) -> None:
        """Another backend's estimate (``/vanav/NAME/pose`` and its track), as it comes."""
        M, fg = self.M, self.fg
        ts = self._ts(ns)
        pose = self._pose(x[0:3], x[9:13])
        fg.log(f"/vanav/{name}/pose", M.PoseInFrame(timestamp=ts, frame_id="ned", pose=pose), log_time=ns)
        track = self._tracks.setdefault(name, [])
        track.append(pose)
        del track[:-self.track_n]
        fg.log(f"/vanav/{name}/track", M.PosesInFrame(timestamp=ts, frame_id="ned", poses=list(track)), log_time=ns)

    def close(self) -> None:
        self.server.stop()
