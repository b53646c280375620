"""Shared fixtures: simulated missions are cached per session (they are deterministic)."""

from __future__ import annotations

import functools

import numpy as np
import pytest

import vanav


def pytest_configure(config):
    """Compile the numba kernels once, before the xdist workers start (each would otherwise
    compile the same kernels at its first MEKF or smoother run, and so would every command-line
    test's subprocess started before a worker finished): ``vanav compile``'s two processes. With
    the cache in place this only loads it."""
    if hasattr(config, "workerinput") or config.option.collectonly:
        return
    from vanav.warm import compile_kernels

    compile_kernels(jobs=2)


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
