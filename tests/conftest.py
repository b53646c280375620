"""Shared fixtures: simulated missions are cached per session (they are deterministic)."""

from __future__ import annotations

import functools

import numpy as np
import pytest

import vanav


@functools.lru_cache(maxsize=None)
def _sim(name: str, seed: int):
    return vanav.simulate(name, seed=seed)


@pytest.fixture
def sim():
    """``sim(name, seed=0)``: a cached simulated Dataset (do not mutate it)."""
    return lambda name, seed=0: _sim(name, seed)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)
