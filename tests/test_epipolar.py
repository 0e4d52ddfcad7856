"""The epipolar solver recovers T^c/T^c_z on synthetic tracks, survives outliers, refuses degenerate geometry."""

from __future__ import annotations

import numpy as np
import pytest

from companion.nav.epipolar import camera_rotation_from_gyro, solve_translation
from companion.nav.rotation import C_B_C_NOSE, rotvec_to_dcm


def _scene(rng: np.random.Generator, T: np.ndarray, rv: np.ndarray, n: int = 60):
    """Points in front of camera 1; camera 2 displaced by T (camera-1 axes) and rotated by R_c = exp(rv)."""
    X1 = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-10, 10, n), rng.uniform(15, 80, n)])
    R_c = rotvec_to_dcm(rv)  # C_c2^c1
    X2 = (X1 - T) @ R_c  # x2 = R_cᵀ (x1 − T)
    return X1[:, :2] / X1[:, 2:], X2[:, :2] / X2[:, 2:], R_c


def _noisy(rng: np.random.Generator, m1: np.ndarray, m2: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Both views' normalized points with white pixel noise of ``sigma`` added."""
    return m1 + rng.normal(0, sigma, m1.shape), m2 + rng.normal(0, sigma, m2.shape)


@pytest.mark.parametrize("seed", range(5))
def test_noiseless_recovers_direction(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = np.array([rng.normal(0, 0.5), rng.normal(0, 0.3), 3.0 + rng.uniform(0, 3)])
    m1, m2, R_c = _scene(rng, T, rng.normal(0, 0.05, 3))
    sol = solve_translation(m1, m2, R_c, 1e-5, np.random.default_rng(0))
    assert sol.ok
    np.testing.assert_allclose(sol.uv_T, T[:2] / T[2], atol=1e-9)
    assert sol.inliers.all()


def test_twenty_percent_outliers() -> None:
    rng = np.random.default_rng(11)
    T = np.array([0.4, -0.2, 4.0])
    m1, m2, R_c = _scene(rng, T, np.array([0.01, -0.03, 0.02]), n=100)
    bad = rng.choice(100, 20, replace=False)
    m2 = m2.copy()
    m2[bad] = rng.uniform(-0.3, 0.3, (20, 2))
    sol = solve_translation(m1, m2, R_c, 1e-5, np.random.default_rng(0))
    assert sol.ok
    np.testing.assert_allclose(sol.uv_T, T[:2] / T[2], atol=1e-9)
    assert not sol.inliers[bad].any() and sol.inliers.sum() == 80


@pytest.mark.parametrize("baseline", [5.0, 1.5])
def test_noise_and_covariance_consistent(baseline: float) -> None:
    """With pixel noise the reported covariance matches the scatter of the solution (NEES ≈ 2), also at low
    parallax where many tracks move by only a few noise σ."""
    rng = np.random.default_rng(5)
    T = np.array([0.3, 0.1, 5.0]) * baseline / 5.0
    m1, m2, R_c = _scene(rng, T, np.array([0.0, 0.02, 0.0]), n=80)
    sigma = 2.0 / 879.0
    nees = []
    for k in range(300):
        n1, n2 = _noisy(rng, m1, m2, sigma)
        sol = solve_translation(n1, n2, R_c, sigma, np.random.default_rng(k))
        assert sol.ok
        e = sol.uv_T - T[:2] / T[2]
        nees.append(e @ np.linalg.solve(sol.cov, e))
    assert 1.6 < np.mean(nees) < 2.5


def test_rotation_sensitivity_matches_finite_difference() -> None:
    rng = np.random.default_rng(9)
    T = np.array([0.3, -0.4, 4.0])
    m1, m2, R_c = _scene(rng, T, np.array([0.02, 0.01, -0.01]))
    sol = solve_translation(m1, m2, R_c, 1e-5, np.random.default_rng(0))
    eps = 1e-7
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        sp = solve_translation(m1, m2, rotvec_to_dcm(d) @ R_c, 1e-5, np.random.default_rng(0))
        sm = solve_translation(m1, m2, rotvec_to_dcm(-d) @ R_c, 1e-5, np.random.default_rng(0))
        np.testing.assert_allclose((sp.uv_T - sm.uv_T) / (2 * eps), sol.J_rot[:, k], rtol=1e-5, atol=1e-6)


def test_zero_baseline_refused() -> None:
    rng = np.random.default_rng(2)
    m1, m2, R_c = _scene(rng, np.array([0.0, 0.0, 1e-6]), np.array([0.0, 0.01, 0.0]))
    sigma = 1.0 / 450
    m1, m2 = _noisy(rng, m1, m2, sigma)
    sol = solve_translation(m1, m2, R_c, sigma, np.random.default_rng(0))
    assert not sol.ok and sol.reason == "low_parallax"


def test_too_few_tracks_and_lateral_translation() -> None:
    rng = np.random.default_rng(3)
    m1, m2, R_c = _scene(rng, np.array([0.0, 0.0, 3.0]), np.zeros(3), n=3)
    assert solve_translation(m1, m2, R_c, 1e-3, rng).reason == "too_few_tracks"
    # Sideways translation (T_z = 0): the FOE is at infinity; the (u, v) parametrisation is singular.
    m1, m2, R_c = _scene(rng, np.array([3.0, 0.0, 0.0]), np.zeros(3))
    sol = solve_translation(m1, m2, R_c, 1e-3, rng)
    assert not sol.ok or np.hypot(*sol.uv_T) > 1e6


def test_gyro_rotation_integration_matches_convention() -> None:
    """Eqs. 4–6: integrated body increments give C_c2^c1 for a nose camera."""
    rate_b = np.array([0.01, -0.02, 0.3])
    dt, k = 0.01, 50
    R_c = camera_rotation_from_gyro(np.tile(rate_b * dt, (k, 1)), C_B_C_NOSE)
    # Constant body rate: C_b2^b1 = exp([ω t×]); camera: C_b_c C_b2^b1 C_b_cᵀ.
    expected = C_B_C_NOSE @ rotvec_to_dcm(rate_b * dt * k) @ C_B_C_NOSE.T
    np.testing.assert_allclose(R_c, expected, atol=1e-12)


def test_joint_refinement_recovers_rotation_error() -> None:
    """With a wrong R_c (gyro error), the 5-DOF refinement recovers the direction and the rotation correction."""
    from companion.nav.epipolar import refine_motion

    rng = np.random.default_rng(21)
    T = np.array([0.2, -0.1, 6.0])
    m1, m2, R_true = _scene(rng, T, np.array([0.01, 0.02, -0.01]), n=80)
    dtheta = np.array([2e-3, -3e-3, 1e-3])
    R_given = rotvec_to_dcm(dtheta) @ R_true  # R̂ = exp(δθ) R
    start = solve_translation(m1, m2, R_given, 1e-5, np.random.default_rng(0), inlier_chi2=1e12)
    sol = refine_motion(m1, m2, R_given, 1e-5, start)
    assert sol.ok
    np.testing.assert_allclose(sol.uv_T, T[:2] / T[2], atol=1e-9)
    np.testing.assert_allclose(sol.theta, -dtheta, atol=1e-9)


def test_joint_refinement_covariance_consistent() -> None:
    from companion.nav.epipolar import refine_motion

    rng = np.random.default_rng(8)
    T = np.array([0.3, 0.1, 5.0])
    m1, m2, R_c = _scene(rng, T, np.array([0.0, 0.02, 0.0]), n=100)
    sigma = 2.0 / 879.0
    nees = []
    for k in range(200):
        n1, n2 = _noisy(rng, m1, m2, sigma)
        start = solve_translation(n1, n2, R_c, sigma, np.random.default_rng(k))
        sol = refine_motion(n1, n2, R_c, sigma, start)
        assert sol.ok
        e = np.concatenate([sol.uv_T - T[:2] / T[2], sol.theta])
        nees.append(e @ np.linalg.solve(sol.cov, e))
    assert 4.2 < np.mean(nees) < 6.0  # χ² with 5 degrees of freedom


@pytest.mark.parametrize("min_inliers", [0, 1])
def test_frozen_camera_with_min_inliers_below_two_refused(min_inliers: int) -> None:
    """The same tracks twice (a frozen camera): no track moves, so RANSAC has no pair to draw. With min_inliers
    below 2 (a value the configuration no longer accepts) this raised ValueError from rng.choice."""
    m1 = np.random.default_rng(3).uniform(-0.3, 0.3, (30, 2))
    sol = solve_translation(m1, m1.copy(), np.eye(3), 1e-3, np.random.default_rng(0), min_inliers=min_inliers)
    assert not sol.ok and sol.reason == "low_parallax"


def test_sampson_jacobian_matches_finite_differences() -> None:
    """refine_motion's Jacobian of the Sampson errors e_i = r_i/σ_i by (u_T, v_T, θ), the derivative of σ_i
    included, against central differences of e computed here from the essential matrix [t×]R. Noisy tracks, so
    the residuals are not zero and the e ∂σ/∂p term matters (without it the check fails)."""
    from companion.nav.epipolar import _sampson_jacobian
    from companion.nav.rotation import skew

    rng = np.random.default_rng(5)
    T = np.array([1.5, -0.8, 5.0])  # well off the optical axis, where ∂σ/∂p is largest
    m1, m2, R0 = _scene(rng, T, np.array([0.01, -0.02, 0.03]), n=40)
    sigma = 2e-3
    m1, m2 = _noisy(rng, m1, m2, sigma)
    a = np.column_stack([m1, np.ones(len(m1))])
    h2 = np.column_stack([m2, np.ones(len(m2))])

    def sampson(p: np.ndarray) -> np.ndarray:
        R = rotvec_to_dcm(p[2:]) @ R0
        E = skew(np.array([p[0], p[1], 1.0])) @ R
        r = np.sum(a * (h2 @ E.T), axis=1)  # a_iᵀ E h2_i
        var = sigma**2 * (np.sum((h2 @ E.T)[:, :2] ** 2, axis=1) + np.sum((a @ E)[:, :2] ** 2, axis=1))
        return r / np.sqrt(var)

    p0 = np.array([0.25, -0.2, 0.0, 0.0, 0.0])
    t = np.array([p0[0], p0[1], 1.0])
    b = h2 @ R0.T
    c = np.cross(b, a)
    s = np.sqrt(
        sigma**2 * (np.sum(np.cross(t, b)[:, :2] ** 2, axis=1) + np.sum((np.cross(a, t) @ R0)[:, :2] ** 2, axis=1))
    )
    e = (c @ t) / s
    np.testing.assert_allclose(e, sampson(p0), rtol=1e-12)
    J = _sampson_jacobian(a, b, c, t, e, s, R0, sigma)
    h = 1e-6
    fd = np.column_stack([(sampson(p0 + h * d) - sampson(p0 - h * d)) / (2 * h) for d in np.eye(5)])
    scale = np.abs(fd).max()
    assert np.max(np.abs(J - fd)) < 1e-8 * scale  # measured 7e-11: the differences' own error
    J_frozen = np.column_stack([c[:, :2], np.cross(b, np.cross(a, t))]) / s[:, None]  # σ held fixed
    assert np.max(np.abs(J_frozen - fd)) > 1e-3 * scale


@pytest.mark.parametrize("off_axis_deg", [20.0, 35.0])
def test_two_point_solution_is_not_pulled_towards_the_optical_axis(off_axis_deg: float) -> None:
    """Off-axis motion with noise: the mean solved direction is the true one within 3 standard errors. Reweighted
    least squares alone (each σ_i frozen at the previous iterate) lands short of it, towards the optical axis,
    by about 0.9σ of one solution (17–21 standard errors over these 400 pairs)."""
    rng = np.random.default_rng(7)
    ang = np.radians(off_axis_deg)
    errs = []
    for _ in range(400):
        T = 10.0 * np.array([np.sin(ang), 0.3 * np.sin(ang), np.cos(ang)])
        m1, m2, R_c = _scene(rng, T, rng.normal(0, 0.02, 3), n=40)
        sigma = 0.004
        sol = solve_translation(m1 + rng.normal(0, sigma, m1.shape), m2 + rng.normal(0, sigma, m2.shape), R_c,
                                sigma, rng)  # fmt: skip
        if sol.ok:
            errs.append(sol.uv_T - T[:2] / T[2])
    e = np.array(errs)
    assert len(e) > 350
    se = e.std(axis=0) / np.sqrt(len(e))
    assert np.all(np.abs(e.mean(axis=0)) < 3.0 * se), (e.mean(axis=0), se)
