"""Absolute position fixes: GNSS (WGS-84, eqs. (6)-(9)) and fixes already in NED."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vanav.earth import llh_to_ned
from vanav.models.aids import PositionAid

__all__ = ["GnssModel"]


@dataclass(frozen=True)
class GnssModel:
    """A GNSS receiver: NED origin ``(mu0, l0, h0)`` [rad, rad, m], 1-sigma, antenna lever arm."""

    origin: tuple[float, float, float]
    sigma_m: float = 1.0
    lever_arm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def to_ned(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        """Flat-earth NED of geodetic fixes, eqs. (8)-(9)."""
        mu0, l0, h0 = self.origin
        return llh_to_ned(np.radians(lat_deg), np.radians(lon_deg), alt_m, mu0, l0, h0)

    def aid(self, p_n: np.ndarray, sigma_m: float | None = None) -> PositionAid:
        s = self.sigma_m if sigma_m is None or not np.isfinite(sigma_m) else float(sigma_m)
        return PositionAid(p_n, s * s, self.lever_arm, name="gnss")
