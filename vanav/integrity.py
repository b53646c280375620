"""Navigation integrity: how far the horizontal position may be trusted.

``hpl95_m`` -- the horizontal protection level at 95 % -- is the radius that the horizontal
position error stays inside with 95 % probability when the error is the zero-mean Gaussian that
the estimate's covariance describes. For a horizontal covariance ``C`` with eigenvalues
``l1 >= l2`` it is ``sqrt(l1) g(l2 / l1)``, where ``g(rho)`` solves

    P(z1^2 + rho z2^2 <= g^2) = 0.95,   z1, z2 independent standard normal,

from ``g(0) = 1.960`` (all the uncertainty along one axis) to ``g(1) = sqrt(-2 ln 0.05) = 2.448``
(a circular error). ``g`` is tabulated once per probability from the exact one-dimensional
integral ``P = int phi(z2) erf(sqrt((g^2 - rho z2^2) / 2)) dz2`` and interpolated.

The bound is exactly as honest as the covariance: the modelled faults that vanav carries in it
are the DVL's residual calibration (a consider term, ``[dvl] scale_sigma``,
``misalignment_sigma_deg``) and the gated outliers (never fused); an undetected fault beyond
them is not bounded. ``vanav eval`` reports how often the true error exceeded the bound (5 % is
honest; 0 % is a bound too loose to steer by).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

__all__ = ["horizontal_radius", "hpl95"]

_GRID = 257  # points of rho in [0, 1]: linear interpolation to ~2e-6 relative


def _cdf(g: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """``P(z1^2 + rho z2^2 <= g^2)`` for each pair. Where ``g^2 - rho z2^2`` turns negative inside
    the integration range (``rho`` above ~0.04) the variable is ``z2 = (g / sqrt(rho)) sin(phi)``,
    which keeps the integrand smooth; below, the plain integral over [-9, 9] has no such point."""
    from scipy.special import erf

    out = np.empty_like(g)
    small = rho < 0.04
    if np.any(small):
        z = np.linspace(-9.0, 9.0, 4001)
        w = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) * (z[1] - z[0])
        gs, rs = g[small, None], rho[small, None]
        out[small] = np.sum(w * erf(np.sqrt(0.5 * np.maximum(gs**2 - rs * z**2, 0.0))), axis=1)
    if np.any(~small):
        x, wx = np.polynomial.legendre.leggauss(160)
        phi, wphi = 0.5 * math.pi * x, 0.5 * math.pi * wx
        gs, sr = g[~small, None], np.sqrt(rho[~small, None])
        z2 = gs * np.sin(phi) / sr
        dens = np.exp(-0.5 * z2 * z2) / math.sqrt(2.0 * math.pi)
        out[~small] = np.sum(wphi * dens * erf(gs * np.cos(phi) / math.sqrt(2.0)) * gs * np.cos(phi) / sr, axis=1)
    return out


@lru_cache(maxsize=8)
def _table(p: float) -> np.ndarray:
    """``g(rho)`` on an even grid of ``rho`` in [0, 1] for probability ``p`` (regula falsi,
    Illinois variant, between the bounds of one axis and of a circle)."""
    rho = np.linspace(0.0, 1.0, _GRID)
    lo, hi = np.full(_GRID, 0.5), np.full(_GRID, 6.0)
    flo, fhi = _cdf(lo, rho) - p, _cdf(hi, rho) - p
    side = np.zeros(_GRID)
    for _ in range(40):
        g = (lo * fhi - hi * flo) / (fhi - flo)
        f = _cdf(g, rho) - p
        if np.max(np.abs(f)) < 1e-13:
            break
        up = f > 0.0
        hi, fhi = np.where(up, g, hi), np.where(up, f, fhi)
        lo, flo = np.where(up, lo, g), np.where(up, flo, f)
        flo = np.where(up & (side == 1), 0.5 * flo, flo)  # Illinois: halve the stale end
        fhi = np.where(~up & (side == -1), 0.5 * fhi, fhi)
        side = np.where(up, 1, -1)
    return g


def horizontal_radius(C: np.ndarray, p: float = 0.95) -> np.ndarray:
    """The radius that a zero-mean Gaussian horizontal error of covariance ``C`` (``(..., 2, 2)``,
    north and east) stays inside with probability ``p``; NaN where ``C`` is not finite."""
    C = np.asarray(C, dtype=float)
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability {p!r} must lie in (0, 1)")
    a, b, d = C[..., 0, 0], 0.5 * (C[..., 0, 1] + C[..., 1, 0]), C[..., 1, 1]
    with np.errstate(invalid="ignore"):
        half, mean = 0.5 * (a - d), 0.5 * (a + d)
        root = np.sqrt(half * half + b * b)
        l1 = np.maximum(mean + root, 0.0)
        l2 = np.clip(mean - root, 0.0, None)
        rho = np.where(l1 > 0.0, l2 / np.where(l1 > 0.0, l1, 1.0), 1.0)
        r = np.sqrt(l1) * np.interp(rho, np.linspace(0.0, 1.0, _GRID), _table(float(p)))
    return np.where(np.isfinite(a) & np.isfinite(b) & np.isfinite(d), r, np.nan)


def hpl95(C: np.ndarray) -> np.ndarray:
    """``hpl95_m``: :func:`horizontal_radius` at 95 %."""
    return horizontal_radius(C, 0.95)
