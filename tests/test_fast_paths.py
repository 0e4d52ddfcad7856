"""The per-sample shortcuts equal the textbook forms they replace (the replay throughput depends on them).

Each test compares a shortcut with the direct numpy expression on random but plausible states, at a tolerance the
shortcut's own error analysis gives; each fails if the shortcut drops a term or a block.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from companion.nav import state as st
from companion.nav.config import FilterConfig
from companion.nav.covariance import Covariance
from companion.nav.filter import initial_covariance, process_noise
from companion.nav.navigator import Navigator
from companion.nav.rotation import dcm_to_euler, euler_jacobian_phi, skew
from companion.nav.strapdown import _rotate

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
        want = expm(skew(r)) @ C @ expm(skew(c))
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
        cov.reset(dx, has_clone=clone)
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
        J = euler_jacobian_phi(f.nav.C_b_n, dcm_to_euler(f.nav.C_b_n))
        want = np.sqrt(np.diag(J @ f.P[st.ATT, st.ATT] @ J.T))
        np.testing.assert_allclose(e.sd_euler_rad, want, rtol=1e-12)
