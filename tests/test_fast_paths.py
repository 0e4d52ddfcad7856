"""The per-sample shortcuts equal the textbook forms they replace (the replay throughput depends on them).

Each test compares a shortcut with its readable form in :mod:`companion.nav.reference` (or the direct numpy
expression) on random but plausible states, at a tolerance the shortcut's own error analysis gives; each fails if
the shortcut drops a term or a block.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from companion.nav import reference as ref
from companion.nav import state as st
from companion.nav.config import FilterConfig
from companion.nav.covariance import Covariance
from companion.nav.filter import ErrorStateFilter, initial_covariance, process_noise
from companion.nav.navigator import Navigator
from companion.nav.rotation import dcm_to_euler
from companion.nav.strapdown import Strapdown, _rotate
from companion.nav.types import ImuSample

from .conftest import random_error, random_state


@pytest.mark.parametrize("body_rad", [1e-4, 1e-2, 5e-2])
def test_rotate_is_both_exponentials(rng: np.random.Generator, body_rad: float) -> None:
    """exp([r×]) C exp([c×]) as one rotation (BCH to third order in c) against the two matrix exponentials:
    within the terms it leaves out, |r|²|c|/12 + |c|⁴|r|/720 (without its c×(c×ρ)/12 term the error would be
    |c|²|r|/12, about 1e-9 at c = 0.05 rad per axis)."""
    for _ in range(50):
        C = random_state(rng).C_b_n
        r = rng.normal(0, 1e-6, 3)
        c = rng.normal(0, body_rad, 3)
        want = ref.attitude_update_reference(r, C, c)
        got = np.array(_rotate(*r, C.tolist(), *c))
        nr, nc = np.linalg.norm(r), np.linalg.norm(c)
        assert np.max(np.abs(got - want)) < 2.0 * (nr**2 * nc / 12 + nc**4 * nr / 720) + 1e-15
        assert np.max(np.abs(got @ got.T - np.eye(3))) < 2e-15


def _random_covariance(rng: np.random.Generator, clone: bool) -> np.ndarray:
    A = rng.normal(size=(st.N_STATE, st.N_STATE)) * 0.1
    P = A @ A.T + np.eye(st.N_STATE) * 1e-3
    if not clone:
        P[st.N_CORE :, :] = 0.0
        P[:, st.N_CORE :] = 0.0
    return P


def _owner(P: np.ndarray, nav) -> Covariance:
    cov = Covariance(P)
    cov.set_process_noise(process_noise(FilterConfig().imu), st.noise_input(nav))
    return cov


def test_covariance_step_without_clone_equals_the_full_product(rng: np.random.Generator) -> None:
    """Without a clone its rows and columns are zero, so the core-block product is the whole of Φ P Φᵀ."""
    for _ in range(5):
        nav = random_state(rng)
        P = _random_covariance(rng, clone=False)
        a, b = _owner(P, nav), _owner(P, nav)
        F = st.error_dynamics(nav, (0.05, -0.02, -0.981)) * 0.1
        a.propagate(F, 0.1, has_clone=False)
        b.propagate(F, 0.1, has_clone=True)  # the general branch on the same (clone-free) covariance
        np.testing.assert_allclose(a.P, b.P, rtol=1e-12, atol=1e-18)
        assert not np.any(a.P[st.N_CORE :, :]) and not np.any(a.P[:, st.N_CORE :])


@pytest.mark.parametrize("clone", [False, True])
def test_reset_on_blocks_equals_g_p_gt(rng: np.random.Generator, clone: bool) -> None:
    """The ESKF reset applied to the attitude rows and columns only equals G P Gᵀ with the whole G."""
    for _ in range(5):
        cov = Covariance(_random_covariance(rng, clone))
        dx = random_error(rng, clone=True)
        G = np.eye(st.N_STATE)
        G[st.ATT, st.ATT] = st.reset_jacobian(dx[st.ATT])
        if clone:
            G[st.CATT, st.CATT] = st.reset_jacobian(dx[st.CATT])
        want = G @ cov.P @ G.T
        cov.reset(dx, [0] if clone else [])
        np.testing.assert_allclose(cov.P, 0.5 * (want + want.T), rtol=1e-12, atol=1e-15)


def test_estimate_euler_sigma_equals_j_p_jt(rng: np.random.Generator) -> None:
    """The per-epoch Euler σ on floats equals sqrt(diag(J P_φφ Jᵀ)) with the numpy Jacobian."""
    for _ in range(20):
        A = rng.normal(size=(3, 3)) * 0.01
        P0 = initial_covariance(FilterConfig())
        P0[st.ATT, st.ATT] = A @ A.T
        nav = Navigator(FilterConfig(), random_state(rng), P0)
        f = nav.filter
        assert f is not None
        e = nav.estimate()
        assert e is not None
        want = ref.euler_sigma_reference(dcm_to_euler(f.nav.C_b_n), f.P[st.ATT, st.ATT])
        np.testing.assert_allclose(e.sd_euler_rad, want, rtol=1e-12)


@pytest.mark.parametrize("case", ["random", "pitch_89", "zero_velocity"])
def test_error_dynamics_equals_the_block_form(rng: np.random.Generator, case: str) -> None:
    """F written entry by entry against a flat index table equals F assembled block by block (same zeros, same
    entries to round-off): a term moved to the wrong column or dropped shows as an entry off by its size."""
    for _ in range(20):
        s = random_state(rng, pitch_deg=89.0 if case == "pitch_89" else None)
        if case == "zero_velocity":
            s.vel_n_mps = np.zeros(3)
        f_b = np.array([0.0, 0.0, -9.8]) + rng.normal(0, 2, 3)
        got, want = st.error_dynamics(s, f_b), ref.error_dynamics_reference(s, f_b)
        assert np.array_equal(got == 0.0, want == 0.0)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("from_rates", [False, True])
def test_strapdown_step_equals_the_vector_form(rng: np.random.Generator, from_rates: bool) -> None:
    """Strapdown.step on floats against the vector form, run side by side over 255 steps of a manoeuvre at
    100 Hz (short of the periodic re-orthonormalization) with a history reset halfway. What may differ is
    round-off and the attitude composition's left-out BCH terms (≈ 1e-15 rad per step): measured 5e-13 m,
    1e-12 m/s and 1e-13 rad after 255 steps. Dropping the sculling or Coriolis term costs 1e-6 m/s or more."""
    s0 = random_state(rng)
    s0.bias_gyro_rps = rng.normal(0, 1e-3, 3)
    s0.bias_accel_mps2 = rng.normal(0, 0.05, 3)
    ins, want, hist = Strapdown(s0.copy()), s0.copy(), ref.StrapdownHistory()
    dt, w = 0.01, rng.normal(0, 0.5, 3)
    for k in range(255):
        if k == 128:
            ins.reset_history()
            hist = ref.StrapdownHistory()
        dth = (w + rng.normal(0, 0.3, 3)) * dt
        dv = (np.array([0.0, 0.0, -9.8]) + rng.normal(0, 3, 3)) * dt
        t = s0.time_s + (k + 1) * dt
        ins.step(ImuSample(t, dt, dth, dv, from_rates=from_rates))
        want, hist = ref.strapdown_step_reference(want, dth, dv, dt, from_rates, hist)
        want.time_s = t
    e = st.error(ins.state, want)
    assert np.all(np.abs(e[st.POS]) < 1e-9), e[st.POS]  # m
    assert np.all(np.abs(e[st.VEL]) < 1e-10), e[st.VEL]  # m/s
    assert np.all(np.abs(e[st.ATT]) < 1e-11), e[st.ATT]  # rad
    assert ins.state.time_s == want.time_s


@pytest.mark.parametrize("clone", [False, True])
def test_covariance_step_equals_the_trapezoidal_form(rng: np.random.Generator, clone: bool) -> None:
    """flush's P⁺ = Φ (P + ½QΔt) Φᵀ + ½QΔt on the core block and Φ P on the clone columns equals
    Φ P Φᵀ + ½(Φ Q Φᵀ + Q)Δt with the whole transition (the clone constant)."""
    for _ in range(5):
        nav = random_state(rng)
        cov = _owner(_random_covariance(rng, clone), nav)
        dt, acc = 0.1, (0.05, -0.02, -0.981)
        F = st.error_dynamics(nav, (acc[0] / dt, acc[1] / dt, acc[2] / dt))
        want = ref.covariance_step_reference(cov.P.copy(), F, cov._gqg_diag, dt)
        cov.propagate(F * dt, dt, has_clone=clone)
        np.testing.assert_allclose(cov.P, want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("gap_s", [0.6, 3.0])
def test_gap_noise_equals_the_held_error_propagated(rng: np.random.Generator, gap_s: float) -> None:
    """_gap_noise keeps only the attitude → velocity → position chain of a rate error w and a specific-force
    error a held for the gap. Against the same held errors propagated through the full 9-state F (the matrix
    exponential of [dr, dv, φ, w, a]), each entry relative to sqrt(P_ii P_jj) agrees to what Earth rate, transport
    rate and Coriolis add over the gap (measured ≤ 1.3e-4 at 0.6 s, ≤ 2.1e-3 at 3 s); without the T³/6 chain it
    would not."""
    sample_dt = 0.01
    for _ in range(10):
        f = ErrorStateFilter(FilterConfig(), random_state(rng))
        F = st.error_dynamics(f.nav, np.array([0.0, 0.0, -9.8]) + rng.normal(0, 2, 3))
        A = np.zeros((15, 15))
        A[:9, :9] = F[:9, :9]
        A[st.ATT, 9:12] = -np.eye(3)  # φ̇ = −w (isotropic, so resolved in n)
        A[st.VEL, 12:15] = np.eye(3)  # δv̇ = a
        M = expm(A * gap_s)[:9, 9:15]
        n = f.cfg.imu
        var = np.r_[
            [n.gyro_noise_rps_per_sqrt_hz**2 / sample_dt] * 3, [n.accel_noise_mps2_per_sqrt_hz**2 / sample_dt] * 3
        ]
        want = M @ np.diag(var) @ M.T
        got = f._gap_noise(F, gap_s, sample_dt)
        d = np.sqrt(np.diag(want))
        assert np.max(np.abs(got - want) / np.outer(d, d)) < 1e-2
        # The same without the rate error's T³/6 path into position: the position rows are then far off.
        T, F_rv, F_vphi = gap_s, F[st.POS, st.VEL], F[st.VEL, st.ATT]
        J_w = np.vstack([np.zeros((3, 3)), F_vphi * T**2 / 2, np.eye(3) * T])
        J_a = np.vstack([F_rv * T**2 / 2, np.eye(3) * T, np.zeros((3, 3))])
        short = var[0] * (J_w @ J_w.T) + var[3] * (J_a @ J_a.T)
        assert np.max(np.abs(short - want) / np.outer(d, d)) > 0.5
