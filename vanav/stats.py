"""Chi-square distribution for gates and consistency bands (no SciPy at run time).

``chi2_cdf`` is the regularised lower incomplete gamma ``P(k/2, x/2)`` (series below
``a + 1``, Lentz continued fraction above); ``chi2_ppf`` inverts it by bisection to 1e-12.
"""

from __future__ import annotations

import math

__all__ = ["chi2_cdf", "chi2_ppf", "nees_band"]


def _gammainc_lower_regularized(a: float, x: float) -> float:
    if x <= 0.0:
        return 0.0
    gln = math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        ap = a
        for _ in range(10000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return total * math.exp(-x + a * math.log(x) - gln)
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return 1.0 - math.exp(-x + a * math.log(x) - gln) * h


def chi2_cdf(x: float, k: float) -> float:
    """P(X <= x) for X ~ chi-square with ``k`` degrees of freedom."""
    return _gammainc_lower_regularized(0.5 * k, 0.5 * x)


def chi2_ppf(p: float, k: float) -> float:
    """The ``p`` quantile of chi-square with ``k`` degrees of freedom."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi2_ppf: probability {p!r} is not in (0, 1)")
    lo, hi = 0.0, max(1.0, k)
    while chi2_cdf(hi, k) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, k) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def nees_band(dof: int, n_runs: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the mean NEES of ``n_runs`` independent ``dof``-dimensional errors:
    ``chi2_ppf((1 -+ c)/2, n dof) / n``."""
    a = 0.5 * (1.0 - confidence)
    n = n_runs * dof
    return chi2_ppf(a, n) / n_runs, chi2_ppf(1.0 - a, n) / n_runs
