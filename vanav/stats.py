"""The chi-square quantiles of gates and consistency bands, from :mod:`scipy.stats`.

``chi2_ppf`` is cached: gates and bands ask for the same few quantiles many times.
"""

from __future__ import annotations

import functools

from scipy.stats import chi2 as _chi2

__all__ = ["chi2_cdf", "chi2_ppf", "nees_band"]


def chi2_cdf(x: float, k: float) -> float:
    """P(X <= x) for X ~ chi-square with ``k`` degrees of freedom."""
    return float(_chi2.cdf(x, k))


@functools.lru_cache(maxsize=1024)
def chi2_ppf(p: float, k: float) -> float:
    """The ``p`` quantile of chi-square with ``k`` degrees of freedom."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi2_ppf: probability {p!r} is not in (0, 1)")
    return float(_chi2.ppf(p, k))


def nees_band(dof: int, n_runs: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the mean NEES of ``n_runs`` independent ``dof``-dimensional errors:
    ``chi2_ppf((1 -+ c)/2, n dof) / n``."""
    a = 0.5 * (1.0 - confidence)
    n = n_runs * dof
    return chi2_ppf(a, n) / n_runs, chi2_ppf(1.0 - a, n) / n_runs
