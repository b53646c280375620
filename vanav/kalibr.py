"""Kalibr calibrations into a suite: ``imu.yaml`` (noise densities and random walks) and
``camchain.yaml`` / ``camchain-imucam.yaml`` (pinhole intrinsics, radial-tangential distortion,
``T_cam_imu``).

Kalibr's units are vanav's (``accelerometer_noise_density`` [m/s^2/sqrt(Hz)],
``gyroscope_noise_density`` [rad/s/sqrt(Hz)], ``accelerometer_random_walk`` [m/s^3/sqrt(Hz)],
``gyroscope_random_walk`` [rad/s^2/sqrt(Hz)]). ``T_cam_imu`` maps IMU coordinates to camera
coordinates (``p_cam = T_cam_imu p_imu``); with the IMU at the body origin and ``[imu]
rotation_rpy_deg`` rotating IMU axes into the body's, ``T_b^cam = T_cam_imu T_imu^b`` gives
``[camera] t_b_cam_m`` and ``rotation_rpy_deg``. Kalibr's principal point uses OpenCV's pixel
convention (the centre of the top-left pixel at (0, 0)), as vanav does.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from vanav.errors import InputError
from vanav.geometry import rot_to_euler
from vanav.models.tags import R_OPTICAL_FROM_FORWARD
from vanav.suite import CameraConfig, Suite

__all__ = ["import_kalibr"]

_IMU_KEYS = {"accelerometer_noise_density": "accel_noise_density", "gyroscope_noise_density": "gyro_noise_density",
             "accelerometer_random_walk": "accel_random_walk", "gyroscope_random_walk": "gyro_random_walk"}


def _yaml(path: str | os.PathLike) -> dict:
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read ({exc})") from None
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: not a Kalibr file (expected key: value lines)")
    return data


def _number(path, key, value, positive=True) -> float:
    if isinstance(value, str):  # YAML 1.1 reads 2e-3 (no dot) as a string
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or (positive and value <= 0):
        raise InputError(f"{path}: {key}: {value!r} is not a {'positive ' if positive else ''}number")
    return float(value)


def _imu(path, suite: Suite, notes: list) -> Suite:
    data = _yaml(path)
    if "imu0" in data and isinstance(data["imu0"], dict):  # kalibr's output imu.yaml: one entry per IMU
        data = data["imu0"]
    missing = [k for k in _IMU_KEYS if k not in data]
    if missing:
        raise InputError(f"{path}: missing key {missing[0]} (a Kalibr imu.yaml has {', '.join(_IMU_KEYS)} and update_rate)")
    changes = {ours: _number(path, theirs, data[theirs]) for theirs, ours in _IMU_KEYS.items()}
    if "T_i_b" in data or "time_offset" in data:
        notes.append(f"{path}: T_i_b / time_offset are not used (one IMU, the clock of the filter)")
    if "update_rate" in data:
        changes["rate_hz"] = _number(path, "update_rate", data["update_rate"])
    suite = suite.replace(imu=dataclasses.replace(suite.imu, **changes))
    if isinstance(data.get("rostopic"), str):
        suite = suite.replace(topics=dataclasses.replace(suite.topics, imu=data["rostopic"]))
    notes.append(f"{path}: [imu] " + ", ".join(f"{k} = {v:g}" for k, v in changes.items())
                 + (f"; [topics] imu = {data['rostopic']!r}" if isinstance(data.get("rostopic"), str) else ""))
    return suite


def _matrix(path, key, value) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {key}: not a 4x4 matrix of numbers") from None
    if T.shape != (4, 4):
        raise InputError(f"{path}: {key}: not a 4x4 matrix (shape {T.shape})")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{path}: {key}: holds a value that is not finite")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError(f"{path}: {key}: its last row is {T[3].tolist()}, a rigid transform's is [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.linalg.norm(R @ R.T - np.eye(3)) > 1e-3 or np.linalg.det(R) < 0:
        raise InputError(f"{path}: {key}: its 3x3 block is not a rotation")
    u, _, vt = np.linalg.svd(R)  # the nearest exact rotation (Kalibr prints 8 digits)
    T = T.copy()
    T[:3, :3] = u @ vt
    return T


def _camera(path, suite: Suite, cam: str, notes: list) -> Suite:
    data = _yaml(path)
    if cam not in data:
        raise InputError(f"{path}: no camera {cam!r} (cameras: {', '.join(k for k in data if k.startswith('cam')) or 'none'})")
    c = data[cam]
    where = f"{path}: {cam}"
    if not isinstance(c, dict):
        raise InputError(f"{where}: not a camera entry (expected camera_model, intrinsics, ... under it)")
    model = c.get("camera_model", "pinhole")
    if model != "pinhole":
        raise InputError(f"{where}: camera_model {model!r}; vanav's camera is a pinhole (recalibrate with pinhole-radtan)")
    dist_model = c.get("distortion_model", "radtan")
    if dist_model not in ("radtan", "none"):
        raise InputError(f"{where}: distortion_model {dist_model!r}; vanav reads radtan (OpenCV's k1, k2, p1, p2)")
    intr = c.get("intrinsics")
    if not isinstance(intr, list) or len(intr) != 4:
        raise InputError(f"{where}: intrinsics: expected [fu, fv, pu, pv], got {intr!r}")
    fx, fy = (_number(where, "intrinsics (fu, fv)", v) for v in intr[:2])
    cx, cy = (_number(where, "intrinsics (pu, pv)", v, positive=False) for v in intr[2:])
    coeffs = c.get("distortion_coeffs", [0.0, 0.0, 0.0, 0.0]) if dist_model == "radtan" else [0.0] * 4
    if not isinstance(coeffs, list) or len(coeffs) != 4:
        raise InputError(f"{where}: distortion_coeffs: expected [k1, k2, r1, r2], got {coeffs!r}")
    k1, k2, p1, p2 = (_number(where, "distortion_coeffs", v, positive=False) for v in coeffs)
    res = c.get("resolution")
    if not (isinstance(res, list) and len(res) == 2 and all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                                             for v in res)):
        raise InputError(f"{where}: resolution: expected [width, height] in pixels, got {res!r}")
    cfg = suite.camera or CameraConfig()
    changes = dict(fx=fx, fy=fy, cx=cx, cy=cy, distortion=(k1, k2, p1, p2, 0.0), image_size=(res[0], res[1]))
    if "T_cam_imu" in c:
        T = _matrix(where, "T_cam_imu", c["T_cam_imu"])
        R_b_cam = T[:3, :3] @ suite.imu.R_imu_to_body.T  # body -> camera (optical)
        R_mount = R_b_cam.T @ R_OPTICAL_FROM_FORWARD  # the camera's forward-looking mount -> body
        rpy = np.degrees(rot_to_euler(R_mount))
        changes["t_b_cam_m"] = tuple(float(v) for v in T[:3, 3])
        changes["rotation_rpy_deg"] = tuple(float(v) for v in np.round(rpy, 9) + 0.0)
        notes.append(f"{where}: [camera] extrinsics through the base suite's [imu] rotation_rpy_deg = "
                     f"{list(suite.imu.rotation_rpy_deg)} (the IMU at the body origin): import again, with --base, "
                     "after changing it")
    if "T_i_b" in c or "T_cn_cnm1" in c:
        notes.append(f"{where}: T_cn_cnm1 / T_i_b are not used (one camera, one IMU)")
    else:
        notes.append(f"{where}: no T_cam_imu (a camchain from kalibr_calibrate_cameras): [camera] extrinsics kept")
    suite = suite.replace(camera=dataclasses.replace(cfg, **changes))
    if isinstance(c.get("rostopic"), str):
        suite = suite.replace(topics=dataclasses.replace(suite.topics, images=c["rostopic"]))
    shift = c.get("timeshift_cam_imu")
    if isinstance(shift, (int, float)) and shift != 0:
        notes.append(f"{where}: timeshift_cam_imu = {shift:g} s is not applied (vanav takes camera stamps on the IMU "
                     "clock: shift the image stamps by it, t_imu = t_cam + shift)")
    notes.append(f"{where}: [camera] " + ", ".join(f"{k} = {v}" for k, v in changes.items()))
    return suite


def import_kalibr(base: Suite, imu_yaml=None, camchain_yaml=None, camera: str = "cam0") -> tuple[Suite, list[str]]:
    """``base`` with the Kalibr calibrations applied: ``(suite, notes)``, the notes saying what
    each file set (and what was not applied)."""
    if imu_yaml is None and camchain_yaml is None:
        raise InputError("vanav suite import: give --kalibr-imu IMU.yaml and/or --kalibr-camchain CAMCHAIN.yaml")
    notes: list[str] = []
    suite = base
    if imu_yaml is not None:
        suite = _imu(imu_yaml, suite, notes)
    if camchain_yaml is not None:
        suite = _camera(camchain_yaml, suite, camera, notes)
    from vanav.suite import suite_from_dict

    try:  # what is written must read back: every key through the suite's own checks
        suite_from_dict(suite.to_dict(), "the imported suite")
    except InputError as exc:
        files = " and ".join(str(f) for f in (imu_yaml, camchain_yaml) if f is not None)
        raise InputError(f"{files}: gives a suite vanav cannot use ({exc})") from None
    return suite, notes
