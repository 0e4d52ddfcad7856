"""F agrees with finite differences taken through the filter's own error definition."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from companion.nav import state as st
from companion.nav.reference import nav_rates
from companion.nav.rotation import rotvec_to_dcm
from companion.nav.types import NavState

from .conftest import random_error, random_state


def _advance(s: NavState, w_ib: np.ndarray, f_b: np.ndarray, dt: float) -> NavState:
    """First-order step along the continuous navigation equations (exact derivative at dt → 0)."""
    r = nav_rates(s, w_ib, f_b)
    C = rotvec_to_dcm(-r["omega_in_n"] * dt) @ s.C_b_n @ rotvec_to_dcm(w_ib * dt)
    return NavState(
        s.time_s + dt,
        s.lat_rad + r["lat_dot"] * dt,
        s.lon_rad + r["lon_dot"] * dt,
        s.alt_m + r["h_dot"] * dt,
        s.vel_n_mps + r["vel_dot"] * dt,
        C,
        s.bias_gyro_rps,
        s.bias_accel_mps2,
    )


def _error_rate(truth: NavState, dx: np.ndarray, w_true: np.ndarray, f_true: np.ndarray) -> np.ndarray:
    """d/dt (est ⊖ truth) by central differences, the estimate driven by bias-corrected measurements."""
    est = st.perturb(truth, dx)
    # Measurements carry the true bias; the estimate removes its own, so its rates are off by −δb.
    w_est = w_true - dx[st.BG]
    f_est = f_true - dx[st.BA]

    def central(h: float) -> np.ndarray:
        ep = st.error(_advance(est, w_est, f_est, h), _advance(truth, w_true, f_true, h))
        em = st.error(_advance(est, w_est, f_est, -h), _advance(truth, w_true, f_true, -h))
        return (ep - em) / (2 * h)

    # Richardson extrapolation: O(h⁴) truncation while h stays large enough for round-off in latitude.
    h = 0.04
    return (4.0 * central(h / 2) - central(h)) / 3.0


def _fd_error_rate(truth: NavState, dx: np.ndarray, w: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Finite-difference δẋ per unit δx. Position rows use a larger perturbation: their nonlinearity is tiny
    but latitude round-off (1e-16 rad ≈ 1 nm) swamps a small one."""
    small, large = 1e-5, 0.5
    fd = _error_rate(truth, small * dx, w, f) / small
    fd[st.POS] = (_error_rate(truth, large * dx, w, f) / large)[st.POS]
    return fd


def _scaled_dx(rng: np.random.Generator) -> np.ndarray:
    return random_error(rng)


@pytest.mark.parametrize("case", ["random", "pitch_up_89", "pitch_down_89", "heading_wrap", "zero_velocity"])
def test_F_matches_finite_differences(case: str) -> None:
    rng = np.random.default_rng(zlib.crc32(case.encode()))
    for _ in range(8):
        if case == "random":
            truth = random_state(rng)
        elif case == "pitch_up_89":
            truth = random_state(rng, pitch_deg=89.0)
        elif case == "pitch_down_89":
            truth = random_state(rng, pitch_deg=-89.0)
        elif case == "heading_wrap":
            truth = random_state(rng)
            from companion.nav.rotation import euler_to_dcm

            truth.C_b_n = euler_to_dcm(0.1, 0.05, math.pi - 1e-6)
        else:
            truth = random_state(rng)
            truth.vel_n_mps = np.zeros(3)
        w = rng.normal(0, 0.3, 3)
        f = np.array([0.0, 0.0, -9.8]) + rng.normal(0, 2, 3)
        dx = _scaled_dx(rng)
        F = st.error_dynamics(truth, f)
        # Relative to Σ|F_ij δx_j|: second-order terms at ε = 1e-5 and round-off stay below 1e-5 (measured ≤ 1e-6).
        fd = _fd_error_rate(truth, dx, w, f)
        lin = F @ dx
        scale = np.abs(F) @ np.abs(dx) + 1e-12
        err = np.abs(fd - lin) / scale
        # Position rows are limited by latitude round-off in the difference quotient (≈1e-5 of the row).
        assert np.max(err[st.POS]) < 1e-4, (case, np.argmax(err), fd, lin)
        assert np.max(err[3:]) < 1e-5, (case, np.argmax(err), fd, lin)


def test_F_catches_a_wrong_term() -> None:
    """The check above is sharp enough to see a missing Coriolis term (so it can fail)."""
    rng = np.random.default_rng(7)
    truth = random_state(rng)
    truth.vel_n_mps = np.array([30.0, -20.0, 5.0])
    w, f = rng.normal(0, 0.3, 3), np.array([0.0, 0.0, -9.8])
    dx = _scaled_dx(rng)
    F = st.error_dynamics(truth, f)
    F_bad = F.copy()
    F_bad[st.VEL, st.VEL] = 0.0
    fd = _fd_error_rate(truth, dx, w, f)
    scale = np.abs(F) @ np.abs(dx) + 1e-12
    assert np.max(np.abs(fd - F @ dx) / scale) < 1e-5
    assert np.max(np.abs(fd - F_bad @ dx) / scale) > 1e-5


def test_process_noise_is_attitude_independent() -> None:
    """The filter takes G Q Gᵀ as a constant diagonal (each sensor's noise is isotropic); it is, at any attitude,
    and with an anisotropic gyro noise it would not be (so the check can fail)."""
    from companion.nav.config import FilterConfig
    from companion.nav.filter import ErrorStateFilter, process_noise

    rng = np.random.default_rng(11)
    filt = ErrorStateFilter(FilterConfig(), random_state(rng))
    Qc, held = process_noise(filt.cfg.imu), filt._cov._gqg_diag  # what the covariance owner propagates with
    for _ in range(20):
        G = st.noise_input(random_state(rng))
        assert np.allclose(G @ Qc @ G.T, np.diag(held), rtol=0.0, atol=1e-12 * Qc.max())
    Q_aniso = Qc.copy()
    Q_aniso[0, 0] *= 4.0
    G = st.noise_input(random_state(rng))
    GQG = G @ Q_aniso @ G.T
    assert not np.allclose(GQG, np.diag(np.diag(GQG)), rtol=0.0, atol=1e-12 * Qc.max())
