"""Rotation helpers (round trips, skew, orthonormalize, the Euler Jacobian of the attitude error) and the WGS-84
Earth model (radii, gravity and their partials, frame conversions, rates) against independent references."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from pymap3d import rcurve

from companion.nav import earth
from companion.nav import rotation as rot

WGS84 = pymap3d.Ellipsoid.from_name("wgs84")


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _random_dcm(rng: np.random.Generator) -> np.ndarray:
    return rot.rotvec_to_dcm(rng.uniform(0.0, math.pi) * _unit(rng))


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.asarray(rot.wrap_pi(a))


# -- rotations ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("pitch_deg", [0.0, 30.0, -60.0, 89.9, -89.9])
def test_euler_dcm_round_trip(pitch_deg: float) -> None:
    rng = np.random.default_rng(int(1000 + pitch_deg * 10))
    for _ in range(50):
        roll, yaw = rng.uniform(-math.pi, math.pi, 2)
        pitch = math.radians(pitch_deg)
        C = rot.euler_to_dcm(roll, pitch, yaw)
        np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(C) == pytest.approx(1.0, abs=1e-14)
        r2, p2, y2 = rot.dcm_to_euler(C)
        # Near ±90° pitch roll and yaw are ill-conditioned (1/cos p ≈ 600): allow for that amplification.
        tol = 1e-13 / max(math.cos(pitch), 1e-3)
        assert abs(_wrap(r2 - roll)) < tol and abs(p2 - pitch) < tol and abs(_wrap(y2 - yaw)) < tol
        np.testing.assert_allclose(rot.euler_to_dcm(r2, p2, y2), C, atol=1e-14)


def test_euler_matches_composition_and_wraps_yaw() -> None:
    def Rx(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    def Ry(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    def Rz(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    np.testing.assert_allclose(rot.euler_to_dcm(0.3, -0.2, 2.0), Rz(2.0) @ Ry(-0.2) @ Rx(0.3), atol=1e-15)
    # Yaw beyond ±π comes back wrapped into (−π, π]; the DCM is the same.
    for yaw in (3.5, -3.5, math.pi + 1e-9, -math.pi - 1e-9, 7.0, 4 * math.pi - 0.1):
        _, _, y2 = rot.dcm_to_euler(rot.euler_to_dcm(0.1, 0.2, yaw))
        assert -math.pi < y2 <= math.pi
        assert abs(_wrap(y2 - yaw)) < 1e-12
    _, _, y_pi = rot.dcm_to_euler(rot.euler_to_dcm(0.0, 0.0, math.pi))
    assert abs(abs(y_pi) - math.pi) < 1e-15
    assert rot.wrap_pi(math.pi) == pytest.approx(-math.pi)
    np.testing.assert_allclose(rot.wrap_pi(np.array([0.1, 2 * math.pi + 0.1, -2 * math.pi - 0.1])), [0.1, 0.1, -0.1])


def test_quaternion_round_trips_and_convention() -> None:
    rng = np.random.default_rng(2)
    for _ in range(200):
        C = _random_dcm(rng)
        q = rot.dcm_to_quat(C)
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(rot.quat_to_dcm(q), C, atol=1e-14)
        q2 = rng.normal(size=4)
        q2 *= np.sign(q2[0]) / np.linalg.norm(q2)
        np.testing.assert_allclose(rot.dcm_to_quat(rot.quat_to_dcm(q2)), q2, atol=1e-14)
        np.testing.assert_allclose(rot.quat_to_dcm(3.7 * q2), rot.quat_to_dcm(q2), atol=1e-15)  # normalizes
    # Hamilton, scalar first, q_b_n ≡ C_b_n: q = [cos(a/2), sin(a/2) k] is exp([a k×]).
    for _ in range(50):
        k, a = _unit(rng), rng.uniform(0, math.pi)
        q = np.concatenate([[math.cos(a / 2)], math.sin(a / 2) * k])
        np.testing.assert_allclose(rot.quat_to_dcm(q), rot.rotvec_to_dcm(a * k), atol=1e-15)
    # Every branch of dcm_to_quat (trace ≤ 0 with each diagonal element largest), including exactly π.
    for axis in np.eye(3):
        for a in (math.pi, math.pi - 1e-3, 2.5):
            k = axis + 0.05 * _unit(rng)
            C = rot.rotvec_to_dcm(a * k / np.linalg.norm(k))
            assert np.trace(C) <= 0.0 and int(np.argmax(np.diag(C))) == int(np.argmax(axis))
            np.testing.assert_allclose(rot.quat_to_dcm(rot.dcm_to_quat(C)), C, atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-7, 1e-6, 1.1e-6, 1e-4, 0.1, 1.0, 2.0, 3.0])
def test_rotvec_round_trip(angle: float) -> None:
    rng = np.random.default_rng(int(angle * 1e6) % 2**32)
    for _ in range(50):
        rv = angle * _unit(rng)
        C = rot.rotvec_to_dcm(rv)
        np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-15)
        rv2 = rot.dcm_to_rotvec(C)
        np.testing.assert_allclose(rv2, rv, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(rot.rotvec_to_dcm(rv2), C, atol=1e-14)


@pytest.mark.parametrize("gap", [1e-3, 1e-4, 1e-5, 1e-6, 1e-7])
def test_rotvec_round_trip_near_pi(gap: float) -> None:
    rng = np.random.default_rng(int(-math.log10(gap)))
    worst_C = worst_rv = 0.0
    for _ in range(200):
        rv = (math.pi - gap) * _unit(rng)
        C = rot.rotvec_to_dcm(rv)
        rv2 = rot.dcm_to_rotvec(C)
        worst_C = max(worst_C, float(np.abs(rot.rotvec_to_dcm(rv2) - C).max()))
        worst_rv = max(worst_rv, float(np.abs(rv2 - rv).max()))
    assert worst_C < 1e-10 and worst_rv < 1e-10, (worst_C, worst_rv)


def test_rotvec_at_exactly_pi_is_either_sign() -> None:
    """At π the rotation vector is ±π k; both give the same DCM (to the √ε of acos at −1)."""
    rng = np.random.default_rng(9)
    for axis in [*np.eye(3), *(_unit(rng) for _ in range(20))]:
        C = rot.rotvec_to_dcm(math.pi * axis)
        rv2 = rot.dcm_to_rotvec(C)
        assert np.linalg.norm(rv2) == pytest.approx(math.pi, abs=1e-7)
        assert min(np.abs(rv2 - math.pi * axis).max(), np.abs(rv2 + math.pi * axis).max()) < 1e-7
        np.testing.assert_allclose(rot.rotvec_to_dcm(rv2), C, atol=1e-7)


def test_rotvec_to_dcm_small_angle_series_is_continuous() -> None:
    """The Taylor branch (a² < 1e-12) and Rodrigues agree across the switch."""
    rng = np.random.default_rng(4)
    k = _unit(rng)
    below = rot.rotvec_to_dcm((1e-6 * (1 - 1e-9)) * k)
    above = rot.rotvec_to_dcm((1e-6 * (1 + 1e-9)) * k)
    np.testing.assert_allclose(below, above, atol=1e-15)
    np.testing.assert_allclose(rot.rotvec_to_dcm(1e-7 * k), np.eye(3) + rot.skew(1e-7 * k), atol=1e-14)


def test_skew() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        a, b = rng.normal(size=3), rng.normal(size=3)
        S = rot.skew(a)
        np.testing.assert_allclose(S @ b, np.cross(a, b), atol=1e-15)
        np.testing.assert_array_equal(S, -S.T)
        np.testing.assert_allclose(S @ a, 0.0, atol=1e-15)
        C = _random_dcm(rng)
        np.testing.assert_allclose(C @ S @ C.T, rot.skew(C @ a), atol=1e-14)  # [(Ca)×] = C[a×]Cᵀ


def test_orthonormalize() -> None:
    rng = np.random.default_rng(6)
    for _ in range(50):
        C = _random_dcm(rng)
        noisy = C + rng.normal(0, 1e-6, (3, 3))
        R = rot.orthonormalize(noisy)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
        assert np.abs(R - C).max() < 1e-5  # nearest rotation: within the perturbation
        np.testing.assert_allclose(rot.orthonormalize(R), R, atol=1e-15)
        np.testing.assert_allclose(rot.orthonormalize(C), C, atol=1e-15)
        # A reflection is turned into a proper rotation, not passed through.
        R_flip = rot.orthonormalize(-C)
        np.testing.assert_allclose(R_flip @ R_flip.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R_flip) == pytest.approx(1.0, abs=1e-14)


def _fd_euler_jacobian(C: np.ndarray, eps: float) -> np.ndarray:
    """d[roll, pitch, yaw]/dφ by central differences through the error definition C_hat = exp(−[φ×]) C."""
    J = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        ep = np.array(rot.dcm_to_euler(rot.rotvec_to_dcm(-d) @ C))
        em = np.array(rot.dcm_to_euler(rot.rotvec_to_dcm(d) @ C))
        J[:, k] = _wrap(ep - em) / (2 * eps)  # roll and yaw may straddle ±π
    return J


@pytest.mark.parametrize("pitch_deg", [None, 0.0, 75.0, -75.0, 89.0, -89.0, 89.9, -89.9])
@pytest.mark.parametrize("yaw", [None, math.pi - 1e-9, -math.pi + 1e-9])
def test_euler_jacobian_phi_matches_finite_differences(pitch_deg: float | None, yaw: float | None) -> None:
    rng = np.random.default_rng(77)
    for _ in range(10):
        p = rng.uniform(-1.2, 1.2) if pitch_deg is None else math.radians(pitch_deg)
        y = rng.uniform(-math.pi, math.pi) if yaw is None else yaw
        C = rot.euler_to_dcm(rng.uniform(-math.pi, math.pi), p, y)
        J = rot.euler_jacobian_phi(C)
        eps = 1e-7 * max(math.cos(p), 1e-3)  # keep ε·|J| small where 1/cos(pitch) is large
        fd = _fd_euler_jacobian(C, eps)
        np.testing.assert_allclose(fd, J, rtol=1e-5, atol=1e-6 * np.abs(J).max())
        # Euler-angle covariance from a φ covariance (what Navigator.estimate reports) is J P Jᵀ.
        P = np.diag([1e-4, 4e-4, 9e-4])
        np.testing.assert_allclose(fd @ P @ fd.T, J @ P @ J.T, rtol=1e-4, atol=1e-9 * np.abs(J).max() ** 2)


def test_euler_jacobian_wrong_sign_or_frame_is_detected() -> None:
    """The FD check is sharp: the Euler rate map without the minus sign, or E⁻¹ taken for body rates, fails."""
    rng = np.random.default_rng(78)
    C = rot.euler_to_dcm(0.4, 0.3, 1.1)
    J = rot.euler_jacobian_phi(C)
    fd = _fd_euler_jacobian(C, 1e-7)
    np.testing.assert_allclose(fd, J, rtol=1e-5, atol=1e-6)
    assert np.abs(fd - (-J)).max() > 0.1
    J_body = J @ C  # the same map applied to a body-frame φ: wrong for C_hat = exp(−[φ×]) C
    assert np.abs(fd - J_body).max() > 0.1
    J_col = J.copy()
    J_col[:, 2] = rng.normal(size=3)
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(fd, J_col, rtol=1e-5, atol=1e-6)


# -- Earth model ----------------------------------------------------------------------------------------------
def test_wgs84_constants() -> None:
    assert earth.A_M == 6378137.0
    np.testing.assert_allclose(1.0 / earth.F, 298.257223563, rtol=1e-12)
    np.testing.assert_allclose(earth.B_M, 6356752.314245, atol=1e-6)
    np.testing.assert_allclose(earth.M_GEODETIC, 0.00344978650684, rtol=1e-11)  # m = ω²a²b/GM
    np.testing.assert_allclose(earth.E2, 6.69437999014e-3, rtol=1e-11)
    assert earth.OMEGA_IE_RPS == 7.292115e-5
    assert earth.GM_M3PS2 == 3.986004418e14


LATS_DEG = [-89.9, -70.0, -45.0, -10.0, 0.0, 1e-6, 20.0, 45.0, 60.0, 89.9, 90.0]


@pytest.mark.parametrize("lat_deg", LATS_DEG)
def test_radii_against_pymap3d(lat_deg: float) -> None:
    lat = math.radians(lat_deg)
    r_m, r_n = earth.radii(lat)
    assert r_m == pytest.approx(float(rcurve.meridian(lat, ell=WGS84, deg=False)), rel=1e-13)
    assert r_n == pytest.approx(float(rcurve.transverse(lat, ell=WGS84, deg=False)), rel=1e-13)
    assert r_m <= r_n + 1e-6  # equal at the poles


def test_radii_at_equator_and_pole() -> None:
    a, b = earth.A_M, earth.B_M
    r_m, r_n = earth.radii(0.0)
    assert r_m == pytest.approx(b * b / a, rel=1e-14) and r_n == pytest.approx(a, rel=1e-15)
    r_m, r_n = earth.radii(math.pi / 2)
    assert r_m == pytest.approx(a * a / b, rel=1e-14) and r_n == pytest.approx(a * a / b, rel=1e-14)


@pytest.mark.parametrize("lat_deg", LATS_DEG[:-1])
def test_radii_dlat_against_finite_differences(lat_deg: float) -> None:
    lat, h = math.radians(lat_deg), 1e-5
    fd = (np.array(earth.radii(lat + h)) - np.array(earth.radii(lat - h))) / (2 * h)
    # Relative to R: round-off of R (1e-16·R) over 2h, and the O(h²) truncation.
    np.testing.assert_allclose(earth.radii_dlat(lat), fd, atol=1e-9 * earth.A_M)
    # At 45° the derivatives are large (tens of km per radian); the check is not vacuous there.
    if lat_deg == 45.0:
        assert min(abs(v) for v in earth.radii_dlat(lat)) > 1e4


def test_gravity_at_equator_and_pole() -> None:
    assert earth.gravity(0.0, 0.0) == pytest.approx(earth.GAMMA_E_MPS2, rel=1e-14)
    assert earth.gravity(math.pi / 2, 0.0) == pytest.approx(earth.GAMMA_P_MPS2, rel=1e-14)
    assert earth.gravity(-math.pi / 2, 0.0) == pytest.approx(earth.GAMMA_P_MPS2, rel=1e-14)
    # WGS-84 normal gravity (NIMA TR8350.2 eq. 4-1 with its published k = 0.00193185265241, e² and m).
    assert earth.GAMMA_E_MPS2 == 9.7803253359 and earth.GAMMA_P_MPS2 == 9.8321849378
    for lat_deg in (0.0, 17.0, 45.0, 63.0, 90.0):
        s2 = math.sin(math.radians(lat_deg)) ** 2
        gamma = 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - 0.00669437999013 * s2)
        assert earth.gravity(math.radians(lat_deg), 0.0) == pytest.approx(gamma, abs=1e-10)
    assert earth.gravity(math.radians(45.0), 0.0) == pytest.approx(9.8061977694, abs=1e-10)
    # Free-air gradient at the equator, −2γ_e/a (1 + f + m) = −0.30877 mGal/m.
    _, dg_dh = earth.gravity_partials(0.0, 0.0)
    assert dg_dh == pytest.approx(-3.0877e-6, abs=1e-10)
    assert earth.gravity(0.3, 1000.0) < earth.gravity(0.3, 0.0) - 3e-3  # lighter 1 km up


@pytest.mark.parametrize("lat_deg", [-80.0, -45.0, -5.0, 0.0, 30.0, 45.0, 60.0, 89.0])
@pytest.mark.parametrize("alt_m", [-100.0, 0.0, 50.0, 3000.0, 20000.0])
def test_gravity_partials_against_finite_differences(lat_deg: float, alt_m: float) -> None:
    lat = math.radians(lat_deg)
    dg_dlat, dg_dh = earth.gravity_partials(lat, alt_m)
    hl, hh = 1e-5, 1.0
    fd_lat = (earth.gravity(lat + hl, alt_m) - earth.gravity(lat - hl, alt_m)) / (2 * hl)
    fd_h = (earth.gravity(lat, alt_m + hh) - earth.gravity(lat, alt_m - hh)) / (2 * hh)
    assert dg_dlat == pytest.approx(fd_lat, abs=1e-9)  # ∂g/∂lat peaks at ≈ 0.052 m/s²/rad
    assert dg_dh == pytest.approx(fd_h, rel=1e-8)


def test_gravity_partials_wrong_term_is_detected() -> None:
    """The lat partial's height-correction term is ≈ 5e-8 at 20 km: the check above sees it."""
    lat, alt = math.radians(45.0), 20000.0
    dg_dlat, _ = earth.gravity_partials(lat, alt)
    fd = (earth.gravity(lat + 1e-5, alt) - earth.gravity(lat - 1e-5, alt)) / 2e-5
    s, c = math.sin(lat), math.cos(lat)
    without_h_term = dg_dlat - earth.gravity(lat, 0.0) * 2.0 / earth.A_M * 4.0 * earth.F * s * c * alt
    assert abs(without_h_term - fd) > 1e-8 > abs(dg_dlat - fd)


def _place(rng: np.random.Generator, lat_max_deg: float, alt_lo_m: float, alt_hi_m: float) -> tuple[float, ...]:
    """A random place: latitude within ±``lat_max_deg``, any longitude [rad], altitude in the range [m]."""
    lat = math.radians(rng.uniform(-lat_max_deg, lat_max_deg))
    return lat, math.radians(rng.uniform(-180, 180)), rng.uniform(alt_lo_m, alt_hi_m)


def test_geodetic_ecef_ned_round_trips() -> None:
    rng = np.random.default_rng(10)
    for _ in range(100):
        lat, lon, alt = _place(rng, 89.99, -400, 20000)
        r = earth.geodetic_to_ecef(lat, lon, alt)
        lat2, lon2, alt2 = earth.ecef_to_geodetic(r)
        assert abs(lat2 - lat) < 1e-12 and abs(_wrap(lon2 - lon)) < 1e-12 and abs(alt2 - alt) < 1e-6
        # A point a few km away, through the NED frame at the first one.
        lat_b, lon_b, alt_b = lat + rng.normal(0, 1e-3), lon + rng.normal(0, 1e-3), alt + rng.normal(0, 500)
        n = earth.geodetic_to_ned(lat_b, lon_b, alt_b, lat, lon, alt)
        np.testing.assert_allclose(
            earth.C_n_e(lat, lon) @ n, earth.geodetic_to_ecef(lat_b, lon_b, alt_b) - r, atol=1e-6
        )  # NED is C_e_n (r_b − r_a)
        lat3, lon3, alt3 = earth.ned_to_geodetic(n, lat, lon, alt)
        assert abs(lat3 - lat_b) < 1e-12 and abs(_wrap(lon3 - lon_b)) < 1e-12 and abs(alt3 - alt_b) < 1e-6


@pytest.mark.parametrize("lat_deg", [-90.0, -60.0, -20.0, 0.0, 33.0, 45.0, 70.0, 90.0])
def test_C_n_e(lat_deg: float) -> None:
    rng = np.random.default_rng(int(lat_deg) + 200)
    lat = math.radians(lat_deg)
    for lon in (*rng.uniform(-math.pi, math.pi, 5), math.pi, -math.pi):
        C = earth.C_n_e(lat, lon)
        np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(C) == pytest.approx(1.0, abs=1e-15)
        # Down is the inward ellipsoid normal: close to −r/|r| (geodetic vs geocentric latitude ≤ 0.193°).
        r = earth.geodetic_to_ecef(lat, lon, 100.0)
        down = C @ np.array([0.0, 0.0, 1.0])
        ang = math.degrees(math.acos(np.clip(-down @ r / np.linalg.norm(r), -1, 1)))
        assert ang < 0.1925
        if lat_deg in (0.0, 90.0, -90.0):
            assert ang < 1e-6
        # Against pymap3d: an NED vector is the ENU vector (e, n, −d) in ECEF axes.
        v = rng.normal(size=3)
        u = np.array(pymap3d.enu2uvw(v[1], v[0], -v[2], lat, lon, deg=False))
        np.testing.assert_allclose(C @ v, u, atol=1e-14)
        # By definition: the columns are the ECEF directions of moving north, east, and down.
        if abs(lat_deg) < 90.0:
            for k in range(3):
                d = np.zeros(3)
                d[k] = 1.0
                dr = earth.geodetic_to_ecef(*earth.displace(lat, lon, 100.0, d)) - earth.geodetic_to_ecef(
                    *earth.displace(lat, lon, 100.0, -d)
                )
                np.testing.assert_allclose(dr / 2.0, C[:, k], atol=1e-6)


def test_earth_rate_is_the_polar_axis_in_ned() -> None:
    for lat in np.radians([-70.0, 0.0, 30.0, 89.0]):
        w_n = earth.earth_rate_n(float(lat))
        np.testing.assert_allclose(earth.C_n_e(float(lat), 0.7) @ w_n, [0.0, 0.0, earth.OMEGA_IE_RPS], atol=1e-20)


def test_ned_offset_and_displace_are_inverse() -> None:
    rng = np.random.default_rng(12)
    for _ in range(200):
        lat, lon, alt = _place(rng, 85, -100, 5000)
        d = rng.normal(0, 200, 3)
        p = earth.displace(lat, lon, alt, d)
        np.testing.assert_allclose(earth.ned_offset(*p, lat, lon, alt), d, atol=1e-7)
        q = (lat + rng.normal(0, 3e-5), lon + rng.normal(0, 3e-5), alt + rng.normal(0, 50))
        back = earth.displace(lat, lon, alt, earth.ned_offset(*q, lat, lon, alt))
        np.testing.assert_allclose(back[:2], q[:2], atol=1e-15)
        assert back[2] == pytest.approx(q[2], abs=1e-9)
        # A first-order metric: it departs from the exact local NED by O(|d|²/R) only.
        exact = earth.geodetic_to_ned(*p, lat, lon, alt)
        assert np.linalg.norm(exact - d) < 5.0 * float(d @ d) / earth.B_M + 1e-6


def test_ned_offset_across_the_antimeridian() -> None:
    lat, alt = math.radians(-40.0), 10.0
    e = earth.ned_offset(lat, -math.pi + 1e-7, alt, lat, math.pi - 1e-7, alt)
    _, R_N = earth.radii(lat)
    np.testing.assert_allclose(e, [0.0, 2e-7 * (R_N + alt) * math.cos(lat), 0.0], rtol=1e-7, atol=1e-9)
    e_back = earth.ned_offset(lat, math.pi - 1e-7, alt, lat, -math.pi + 1e-7, alt)
    np.testing.assert_allclose(e_back, -e, atol=1e-9)


@pytest.mark.parametrize("lat_deg", [-75.0, -30.0, 0.0, 30.0, 60.0, 85.0])
def test_transport_rate_against_definition(lat_deg: float) -> None:
    rng = np.random.default_rng(int(lat_deg) + 500)
    lat = math.radians(lat_deg)
    for _ in range(10):
        lon, h, v = rng.uniform(-math.pi, math.pi), rng.uniform(-100, 10000), rng.normal(0, 50, 3)
        R_M, R_N = earth.radii(lat)
        lat_dot = v[0] / (R_M + h)
        lon_dot = v[1] / ((R_N + h) * math.cos(lat))
        # ω_en^n = [λ̇ cos L, −L̇, −λ̇ sin L]
        w = earth.transport_rate_n(lat, h, v)
        np.testing.assert_allclose(w, [lon_dot * math.cos(lat), -lat_dot, -lon_dot * math.sin(lat)], rtol=1e-14)
        # And by the definition of ω_en: Ċ_n_e = C_n_e [ω_en×] along the motion (vertical motion does not turn n).
        dt = 1e-2
        C_m = earth.C_n_e(lat - lat_dot * dt, lon - lon_dot * dt)
        C_p = earth.C_n_e(lat + lat_dot * dt, lon + lon_dot * dt)
        w_fd = rot.dcm_to_rotvec(C_m.T @ C_p) / (2 * dt)
        np.testing.assert_allclose(w_fd, w, rtol=1e-7, atol=1e-13)
