"""WGS-84 earth model: gravity and the flat-earth geodetic <-> NED map of eqs. (6)-(9).

Latitudes ``mu`` and longitudes ``l`` are in radians, heights in metres above the
ellipsoid. NED positions are relative to an origin ``(mu0, l0, h0)``.
"""

from __future__ import annotations

import numpy as np

from vanav.geometry import ssa

__all__ = [
    "WGS84_A",
    "WGS84_F",
    "WGS84_E2",
    "gravity",
    "radii_of_curvature",
    "llh_to_ned",
    "ned_to_llh",
]

WGS84_A = 6378137.0  #: semi-major axis [m]
WGS84_F = 1.0 / 298.257223563  #: flattening
WGS84_E2 = 2.0 * WGS84_F - WGS84_F**2  #: first eccentricity squared


def gravity(mu):
    """WGS-84 normal gravity [m/s^2] at geodetic latitude ``mu`` [rad] (Somigliana form).

    The closed form used by MSS ``gravity.m``:
    ``g = 9.7803253359 (1 + 0.0019318504 sin^2 mu) / sqrt(1 - 0.006694384442 sin^2 mu)``.
    """
    s2 = np.sin(mu) ** 2
    return 9.7803253359 * (1.0 + 0.001931850400 * s2) / np.sqrt(1.0 - 0.006694384442 * s2)


def radii_of_curvature(mu0):
    """``(R_N, R_M)``: prime-vertical and meridian radii [m] at latitude ``mu0``, eqs. (6)-(7)."""
    d = 1.0 - WGS84_E2 * np.sin(mu0) ** 2
    r_n = WGS84_A / np.sqrt(d)
    r_m = r_n * (1.0 - WGS84_E2) / d
    return r_n, r_m


def llh_to_ned(mu, l, h, mu0: float, l0: float, h0: float) -> np.ndarray:
    """Geodetic -> local NED by the flat-earth approximation, eqs. (8)-(9).

    ``n = (mu - mu0)(R_M + h0)``, ``e = ssa(l - l0)(R_N + h0) cos(mu0)``, ``d = h0 - h``.
    Returns ``(..., 3)``.
    """
    r_n, r_m = radii_of_curvature(mu0)
    n = (np.asarray(mu, dtype=float) - mu0) * (r_m + h0)
    e = ssa(np.asarray(l, dtype=float) - l0) * (r_n + h0) * np.cos(mu0)
    d = h0 - np.asarray(h, dtype=float)
    return np.stack(np.broadcast_arrays(n, e, d), axis=-1)


def ned_to_llh(p_n: np.ndarray, mu0: float, l0: float, h0: float) -> np.ndarray:
    """Inverse of :func:`llh_to_ned`; returns ``(..., 3)`` ``[mu, l, h]`` (rad, rad, m)."""
    p_n = np.asarray(p_n, dtype=float)
    r_n, r_m = radii_of_curvature(mu0)
    mu = mu0 + p_n[..., 0] / (r_m + h0)
    l = ssa(l0 + p_n[..., 1] / ((r_n + h0) * np.cos(mu0)))
    h = h0 - p_n[..., 2]
    return np.stack([mu, l, h], axis=-1)
