"""The DVL model (Waterlinked A50): lever arm, frame, noise, bottom-lock and range checks.

Eqs. (4)-(5) live in :class:`vanav.models.aids.DvlAid`; this object holds the
extrinsics and limits from ``[dvl]`` and decides which samples may aid at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vanav.models.aids import BeamAid, DvlAid
from vanav.suite import DvlConfig

__all__ = ["DvlModel", "DVL_REJECT_REASONS", "A50_BEAMS", "calibration_sigmas"]

# Waterlinked A50: a convex Janus array of four beams 22.5 deg off the z axis, at azimuths
# 45, 135, 225 and 315 deg; beam k measures A50_BEAMS[k] . v (v in the DVL frame).
_TILT = math.radians(22.5)
A50_BEAMS = np.array([[math.sin(_TILT) * math.cos(a), math.sin(_TILT) * math.sin(a), math.cos(_TILT)]
                      for a in np.radians([45.0, 135.0, 225.0, 315.0])])

DVL_REJECT_REASONS = ("no_bottom_lock", "over_speed", "altitude")
#: a beam's variance per sigma_m_s^2 when the ping reports none: the four-beam solution's horizontal
#: variance is s^2 / (2 sin^2 22.5 deg)
BEAM_VARIANCE_FACTOR = 2.0 * math.sin(_TILT) ** 2


@dataclass(frozen=True)
class DvlModel:
    """DVL at ``lever_arm`` (its position in the body frame), rotated by ``R_dvl_to_body``."""

    lever_arm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R_dvl_to_body: np.ndarray = field(default_factory=lambda: np.eye(3))
    sigma_m_s: float = 0.01
    max_speed_m_s: float = 3.75
    min_altitude_m: float = 0.05
    max_altitude_m: float = 50.0

    @classmethod
    def from_config(cls, cfg: DvlConfig) -> "DvlModel":
        return cls(
            np.asarray(cfg.lever_arm_m, dtype=float),
            cfg.R_dvl_to_body,
            cfg.sigma_m_s,
            cfg.max_speed_m_s,
            cfg.min_altitude_m,
            cfg.max_altitude_m,
        )

    def measure(self, v_b: np.ndarray, w_b: np.ndarray) -> np.ndarray:
        """Noise-free DVL-frame velocity of the DVL point, ``R_d^T (v_b + w_b x l)``; ``(..., 3)``."""
        v_point = np.asarray(v_b) + np.cross(np.asarray(w_b), self.lever_arm)
        return v_point @ self.R_dvl_to_body

    def aid(self, v_dvl: np.ndarray, var=None) -> DvlAid:
        """The measurement object for one accepted sample."""
        return DvlAid(v_dvl, self.sigma_m_s**2 if var is None else var, self.lever_arm, self.R_dvl_to_body)

    def beam_aids(self, beam_v, beam_valid, altitude: float | None = None, cov=None) -> list[BeamAid]:
        """The aids of a ping on which some beams lost bottom lock: one :class:`BeamAid` per beam
        that kept it (finite, within the speed and altitude limits). A beam's variance: from the
        ping's reported 3x3 covariance ``C`` as the A50 solves it from four beams (``C = s^2
        (B'B)^-1``, so ``s^2 = tr(C B'B) / 3``), else the one whose four-beam solution has
        ``sigma_m_s`` horizontally (``s = sqrt(2) sin(22.5 deg) sigma_m_s``)."""
        if self.beam_reject_reason(beam_v, beam_valid, altitude) is not None:
            return []
        var = BEAM_VARIANCE_FACTOR * self.sigma_m_s ** 2
        if cov is not None:
            C = np.asarray(cov, dtype=float).reshape(3, 3)
            if np.all(np.isfinite(C)) and np.all(np.linalg.eigvalsh(0.5 * (C + C.T)) > 0):
                var = float(np.trace(C @ (A50_BEAMS.T @ A50_BEAMS))) / 3.0
        return [BeamAid(float(beam_v[k]), var, A50_BEAMS[k], self.lever_arm, self.R_dvl_to_body)
                for k in _locked(beam_v, beam_valid)]

    def beam_reject_reason(self, beam_v, beam_valid, altitude: float | None = None) -> str | None:
        """Why a partial ping's beams may not aid (``None`` if they may), the full ping's reasons:
        ``altitude`` outside the A50's range, ``over_speed`` for a beam beyond it or (three beams
        or more) a velocity they solve to beyond it."""
        if altitude is not None and np.isfinite(altitude) and altitude >= 0 and not (
                self.min_altitude_m <= altitude <= self.max_altitude_m):
            return "altitude"
        keep = _locked(beam_v, beam_valid)
        if any(abs(float(beam_v[k])) > self.max_speed_m_s for k in keep):
            return "over_speed"
        if len(keep) >= 3:  # the velocity they solve to must be one the DVL can measure, as a full ping's
            v = np.linalg.lstsq(A50_BEAMS[keep], np.asarray(beam_v, dtype=float)[keep], rcond=None)[0]
            if not float(np.linalg.norm(v)) <= self.max_speed_m_s:
                return "over_speed"
        return None

    def reject_reason(self, v_dvl: np.ndarray, valid: bool, altitude: float | None = None) -> str | None:
        """Why a sample may not aid (``None`` if it may): Section 2.4.2 uses bottom-locked samples
        only; the A50 measures up to 3.75 m/s and 0.05-50 m altitude."""
        if not valid:
            return "no_bottom_lock"
        if not np.all(np.isfinite(v_dvl)) or float(np.linalg.norm(v_dvl)) > self.max_speed_m_s:
            return "over_speed"
        if altitude is not None and np.isfinite(altitude) and not (self.min_altitude_m <= altitude <= self.max_altitude_m):
            return "altitude"
        return None


def calibration_sigmas(suite) -> tuple[float, float]:
    """``(scale, misalignment [rad])`` 1-sigma of the DVL's residual calibration (``[dvl]
    scale_sigma``, ``misalignment_sigma_deg``; zeros without a ``[dvl]`` section): what the
    graphs estimate and the MEKF carries as a consider term on the position."""
    dv = getattr(suite, "dvl", None)
    if dv is None:
        return (0.0, 0.0)
    return (float(dv.scale_sigma), math.radians(float(dv.misalignment_sigma_deg)))


def _locked(beam_v, beam_valid) -> list[int]:
    """The beams of a ping that kept lock and report a finite velocity."""
    return [k for k in range(4) if beam_valid[k] and math.isfinite(float(beam_v[k]))]
