"""WGS-84 gravity and the flat-earth NED map, against independent closed forms and exact ECEF."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vanav import earth

A, E2 = 6378137.0, 0.00669437999014  # WGS-84 (published e^2)


def test_gravity_matches_published_normal_gravity():
    # WGS-84 normal gravity: 9.7803253359 at the equator, 9.8321849378 at the poles.
    assert earth.gravity(0.0) == pytest.approx(9.7803253359, abs=1e-10)
    assert earth.gravity(math.pi / 2) == pytest.approx(9.8321849378, abs=1e-8)
    # Somigliana with the published k = 0.00193185265241 at the paper's latitude.
    mu = math.radians(63.4396)
    s2 = math.sin(mu) ** 2
    ref = 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - E2 * s2)
    assert earth.gravity(mu) == pytest.approx(ref, abs=1e-8)
    assert 9.82 < earth.gravity(mu) < 9.823


def test_radii_of_curvature_at_equator_and_pole():
    rn, rm = earth.radii_of_curvature(0.0)
    assert rn == pytest.approx(A, abs=1e-6)
    assert rm == pytest.approx(A * (1 - E2), abs=1e-3)
    rn, rm = earth.radii_of_curvature(math.pi / 2)
    assert rn == pytest.approx(rm, rel=1e-12)
    assert rn == pytest.approx(A / math.sqrt(1 - E2), abs=1e-3)


def _ecef(mu, l, h):
    rn = A / math.sqrt(1 - E2 * math.sin(mu) ** 2)
    return np.array([(rn + h) * math.cos(mu) * math.cos(l), (rn + h) * math.cos(mu) * math.sin(l), (rn * (1 - E2) + h) * math.sin(mu)])


def _ned_exact(mu, l, h, mu0, l0, h0):
    d = _ecef(mu, l, h) - _ecef(mu0, l0, h0)
    sm, cm, sl, cl = math.sin(mu0), math.cos(mu0), math.sin(l0), math.cos(l0)
    R = np.array([[-sm * cl, -sm * sl, cm], [-sl, cl, 0.0], [-cm * cl, -cm * sl, -sm]])
    return R @ d


def test_flat_earth_agrees_with_exact_ecef_within_harbor_distances():
    mu0, l0, h0 = 1.10723532, 0.18151398, 42.166  # the recorded system's origin
    for dn, de in [(100.0, 0.0), (0.0, 100.0), (-80.0, 60.0), (200.0, -150.0)]:
        llh = earth.ned_to_llh(np.array([dn, de, -1.0]), mu0, l0, h0)
        exact = _ned_exact(*llh, mu0, l0, h0)
        # eqs. (8)-(9) neglect curvature: ~d^2 / (2 R) in down, far less in north/east
        np.testing.assert_allclose(exact[:2], [dn, de], atol=0.01)
        assert abs(exact[2] - (-1.0)) < 0.01


def test_ned_round_trip_is_exact():
    mu0, l0, h0 = 1.10723532, 0.18151398, 42.166
    rng = np.random.default_rng(1)
    p = rng.uniform(-500, 500, (100, 3))
    llh = earth.ned_to_llh(p, mu0, l0, h0)
    np.testing.assert_allclose(earth.llh_to_ned(llh[:, 0], llh[:, 1], llh[:, 2], mu0, l0, h0), p, atol=1e-8)


def test_longitude_difference_wraps_across_the_antimeridian():
    mu0, l0 = 0.0, math.pi - 1e-6
    p = earth.llh_to_ned(0.0, -math.pi + 1e-6, 0.0, mu0, l0, 0.0)
    assert p[1] == pytest.approx(2e-6 * A, rel=1e-6)
