"""A perfect IMU integrates back to truth on every trajectory, over 60 s and over 1 h.

Tolerances: the mechanization is second order per step (two-sample coning/sculling, midpoint Earth terms), so
over 60 s at 100 Hz the errors are micrometres in position and nanoradians in attitude, except during
manoeuvres where the trapezoidal height integration leaves about 0.2 mm. Over an hour the free-inertial
vertical channel is unstable (e-folding time √(R/2g) ≈ 570 s), so a 0.2 mm seed grows to centimetres: the
1 h bounds are that growth (×e^{3540/570} ≈ 500) times the 60 s error, with margin. Horizontal errors stay
Schuler-bounded.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.nav import state as st
from companion.nav.strapdown import Strapdown
from companion.nav.types import ImuSample
from sitl.trajectory import Truth, make_trajectory


def _integrate(name: str, duration: float, rate: float = 100.0) -> np.ndarray:
    truth = Truth(make_trajectory(name, duration))
    ins = Strapdown(truth.nav_state(0.0))
    n_chunk = int(60 * rate)
    n = round(duration * rate)
    for k0 in range(0, n, n_chunk):
        k = np.arange(k0, min(k0 + n_chunk, n) + 1)
        t = k / rate
        dth, dv = truth.imu_increments(t[:-1], t[1:])
        for i in range(len(t) - 1):
            ins.step(ImuSample(float(t[i + 1]), 1.0 / rate, dth[i], dv[i]))
    return st.error(ins.state, truth.nav_state(n / rate))


@pytest.mark.parametrize("name", ["paper", "turn", "climb", "crosswind"])
def test_perfect_imu_60s(name: str) -> None:
    e = _integrate(name, 60.0)
    assert np.all(np.abs(e[st.POS][:2]) < 2e-4), e[st.POS]  # m
    assert abs(e[st.POS][2]) < 5e-4, e[st.POS]  # m, trapezoidal height during manoeuvres
    assert np.all(np.abs(e[st.VEL]) < 2e-5), e[st.VEL]  # m/s
    assert np.all(np.abs(e[st.ATT]) < 1e-9), e[st.ATT]  # rad


def test_perfect_imu_1h_level() -> None:
    e = _integrate("paper", 3600.0)
    assert np.all(np.abs(e[st.POS][:2]) < 0.01), e[st.POS]
    assert abs(e[st.POS][2]) < 0.2, e[st.POS]  # vertical channel growth, see module docstring
    assert np.all(np.abs(e[st.VEL]) < 1e-3), e[st.VEL]
    assert np.all(np.abs(e[st.ATT]) < 1e-8), e[st.ATT]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["turn", "climb", "crosswind"])
def test_perfect_imu_1h_manoeuvres(name: str) -> None:
    e = _integrate(name, 3600.0)
    assert np.all(np.abs(e[st.POS][:2]) < 0.05), e[st.POS]
    assert abs(e[st.POS][2]) < 1.0, e[st.POS]
    assert np.all(np.abs(e[st.VEL]) < 5e-3), e[st.VEL]
    assert np.all(np.abs(e[st.ATT]) < 1e-8), e[st.ATT]


def test_mechanization_without_earth_rate_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    """Dropping Earth rate (the paper's eq. 13 simplification) is visible within two minutes: the test can fail."""
    import companion.nav.earth as earth

    truth = Truth(make_trajectory("paper", 120.0))
    t = np.arange(12001) / 100.0
    dth, dv = truth.imu_increments(t[:-1], t[1:])
    monkeypatch.setattr(earth, "OMEGA_IE_RPS", 0.0)
    ins = Strapdown(truth.nav_state(0.0), compiled=False)  # the compiled kernel took the constant when compiled
    for i in range(12000):
        ins.step(ImuSample(float(t[i + 1]), 0.01, dth[i], dv[i]))
    e = st.error(ins.state, truth.nav_state(120.0))
    assert np.max(np.abs(e[st.ATT])) > 1e-3 and np.max(np.abs(e[st.VEL])) > 0.1
