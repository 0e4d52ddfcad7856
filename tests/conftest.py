"""Shared fixtures and helpers for the test-suite."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.data import paths
from companion.nav.rotation import euler_to_dcm
from companion.nav.types import NavState


def random_state(rng: np.random.Generator, pitch_deg: float | None = None, speed: float | None = None) -> NavState:
    """A random but plausible navigation state."""
    lat = math.radians(rng.uniform(-70, 70))
    lon = math.radians(rng.uniform(-180, 180))
    alt = rng.uniform(-100, 3000)
    v = rng.normal(0, 15, 3) if speed is None else speed * np.array([1.0, 0.3, -0.1]) / 1.0484
    pitch = math.radians(rng.uniform(-60, 60) if pitch_deg is None else pitch_deg)
    C = euler_to_dcm(rng.uniform(-math.pi, math.pi), pitch, rng.uniform(-math.pi, math.pi))
    return NavState(0.0, lat, lon, alt, v, C, rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def shared_data(*parts: str) -> Path:
    """A file or folder of the real recordings, found as the commands find it (``companion.data.paths``:
    COMPANION_DATA, ../shared/data, the ``make data`` cache); the test is skipped, saying where it looked, if absent.
    Every test that reads real data goes through here."""
    try:
        return paths.require(*parts)
    except paths.DataNotFoundError as e:
        pytest.skip(f"real data not available: {e}")


def random_error(rng: np.random.Generator, clone: bool = False) -> np.ndarray:
    """A plausible error-state vector (15 core states, plus the 6 clone states when ``clone``)."""
    core = [
        rng.normal(0, 5, 3),
        rng.normal(0, 0.5, 3),
        rng.normal(0, 0.02, 3),
        rng.normal(0, 1e-3, 3),
        rng.normal(0, 0.05, 3),
    ]
    extra = [rng.normal(0, 5, 3), rng.normal(0, 0.02, 3)] if clone else []
    return np.concatenate(core + extra)
