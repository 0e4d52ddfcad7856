"""Truth trajectories: derivatives, strapdown consistency of the IMU signals, increments, helpers."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from companion.nav import earth, rotation
from sitl import geo
from sitl.trajectory import Trajectory, Truth, make_trajectory

NAMES = ["paper", "turn", "climb", "crosswind"]
# Climbing turn with crab: roll, pitch and yaw rates at once, which the named trajectories never combine.
COMBO = Trajectory("combo", turn_rate_rps=0.15, gamma_rad=0.2, crab_rad=0.3, manoeuvre_s=(5.0, 20.0, 2.0))


@pytest.fixture(scope="module")
def truths() -> dict[str, Truth]:
    return {n: Truth(make_trajectory(n)) for n in NAMES} | {"combo": Truth(COMBO)}


def test_vectorised_geo_agrees_with_nav(rng: np.random.Generator) -> None:
    n = 50
    lat, lon = rng.uniform(-1.4, 1.4, n), rng.uniform(-3.1, 3.1, n)
    alt, vel, eul = rng.uniform(-100, 5000, n), rng.normal(0, 30, (n, 3)), rng.uniform(-1.5, 1.5, (n, 3))
    dr = rng.normal(0, 20, (n, 3))
    R_M, R_N = geo.radii(lat)
    g, wie, wen = geo.gravity(lat, alt), geo.earth_rate_n(lat), geo.transport_rate_n(lat, alt, vel)
    C, Cne, r_e = geo.euler_to_dcm(eul), geo.C_n_e(lat, lon), geo.geodetic_to_ecef(lat, lon, alt)
    moved = np.stack(geo.displace(lat, lon, alt, dr), -1)
    for i in range(n):
        assert np.allclose([R_M[i], R_N[i]], earth.radii(lat[i]), rtol=1e-15)
        assert g[i] == pytest.approx(earth.gravity(lat[i], alt[i]), rel=1e-14)
        assert np.allclose(wie[i], earth.earth_rate_n(lat[i]), rtol=1e-15, atol=0)
        assert np.allclose(wen[i], earth.transport_rate_n(lat[i], alt[i], vel[i]), rtol=1e-14, atol=1e-22)
        assert np.allclose(C[i], rotation.euler_to_dcm(*eul[i]), rtol=0, atol=1e-15)
        assert np.allclose(Cne[i], earth.C_n_e(lat[i], lon[i]), rtol=0, atol=1e-15)
        assert np.allclose(r_e[i], earth.geodetic_to_ecef(lat[i], lon[i], alt[i]), rtol=0, atol=1e-6)
        assert np.allclose(moved[i], earth.displace(lat[i], lon[i], alt[i], dr[i]), rtol=1e-15, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_complex_step_agrees_with_central_differences(name: str) -> None:
    tr = make_trajectory(name)
    # Dense around the manoeuvre entry/exit, where the blends make the derivatives largest.
    t = np.concatenate([np.linspace(0.5, 59.5, 60), np.linspace(9.0, 14.0, 101), np.linspace(38.0, 44.0, 121)])
    h = 1e-5
    for f in (tr.euler_rad, tr.vel_n_mps):
        cs = f(t + 1e-20j).imag / 1e-20
        fd = (f(t + h) - f(t - h)) / (2 * h)
        # Central-difference truncation (h²/6·f''') and round-off (ε·|f|/h) are both ≲ 1e-9 here.
        assert np.abs(cs - fd).max() < 1e-7
        assert np.allclose(f(t + 1e-20j).real, f(t), rtol=0, atol=1e-15)


def test_manoeuvres_do_what_they_say(truths: dict[str, Truth]) -> None:
    t = np.array([0.0, 9.9, 25.0, 42.1, 60.0])
    V = 11.0
    turn = truths["turn"].state(t)
    assert np.rad2deg(rotation.wrap_pi(turn.euler_rad[-1, 2] - turn.euler_rad[0, 2])) == pytest.approx(-180.0)
    yaw_rate = turn.omega_nb_b_rps[:, 2] / np.cos(turn.euler_rad[:, 0])  # level: ψ̇ = ω_z / cos φ
    assert yaw_rate[2] == pytest.approx(math.radians(6.0), rel=1e-12)
    assert abs(yaw_rate[1]) < 1e-3 * yaw_rate[2] and abs(yaw_rate[3]) < 1e-3 * yaw_rate[2]
    assert turn.euler_rad[2, 0] == pytest.approx(math.atan(V * math.radians(6.0) / 9.80665))
    climb = truths["climb"].state(t)
    # ∫sin(γ·w) differs from sin(γ)·∫w inside the 3 s blends only: 3 mm of 46 m.
    assert climb.alt_m[-1] - climb.alt_m[0] == pytest.approx(V * math.sin(math.radians(8.0)) * 30.0, rel=1e-4)
    assert climb.euler_rad[2, 1] == pytest.approx(math.radians(8.0))
    cw = truths["crosswind"].state(t)
    course = np.arctan2(cw.vel_n_mps[:, 1], cw.vel_n_mps[:, 0])
    assert np.allclose(np.rad2deg(course - cw.euler_rad[:, 2]), 12.0)
    paper = truths["paper"].state(t)
    assert np.allclose(np.linalg.norm(paper.vel_n_mps, axis=1), V)
    assert paper.lat_rad[0] == math.radians(30.0) and paper.lon_rad[0] == math.radians(114.0)
    assert paper.alt_m[0] == 50.0 and np.allclose(paper.alt_m, 50.0, atol=1e-9)
    ned = earth.geodetic_to_ned(paper.lat_rad[-1], paper.lon_rad[-1], paper.alt_m[-1], *_origin(paper))
    # 660 m on a constant course of 30° (a rhumb line: converging meridians bend it ~1 cm off the tangent plane).
    assert np.allclose(ned[:2], 660.0 * np.array([math.cos(math.radians(30)), math.sin(math.radians(30))]), atol=0.02)


def _origin(s):  # type: ignore[no-untyped-def]
    return float(s.lat_rad[0]), float(s.lon_rad[0]), float(s.alt_m[0])


def assert_navigation_reproduces_truth(truth: Truth, t_eval: Sequence[float]) -> None:
    """Integrate lat, lon, h, v_n, q_b_n from ``truth``'s ω_ib^b and f^b with the nav core's own Earth model and
    compare with its position, velocity and attitude at ``t_eval``."""

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        s = truth.state([t])
        lat, h, v, q = y[0], y[2], y[3:6], y[6:]
        C = rotation.quat_to_dcm(q)
        R_M, R_N = earth.radii(lat)
        w_ie, w_en = earth.earth_rate_n(lat), earth.transport_rate_n(lat, h, v)
        v_dot = C @ s.f_b_mps2[0] - np.cross(2 * w_ie + w_en, v) + np.array([0, 0, earth.gravity(lat, h)])
        w = s.omega_ib_b_rps[0] - C.T @ (w_ie + w_en)
        q_dot = 0.5 * np.array([-q[1:] @ w, *(q[0] * w + np.cross(q[1:], w))])  # q ⊗ (0, ω_nb^b)
        return np.r_[v[0] / (R_M + h), v[1] / ((R_N + h) * math.cos(lat)), -v[2], v_dot, q_dot]

    s0 = truth.nav_state(0.0)
    y0 = np.r_[s0.lat_rad, s0.lon_rad, s0.alt_m, s0.vel_n_mps, rotation.dcm_to_quat(s0.C_b_n)]
    atol = np.r_[1e-15, 1e-15, 1e-9, 1e-11, 1e-11, 1e-11, np.full(4, 1e-13)]
    sol = solve_ivp(rhs, (0.0, float(t_eval[-1])), y0, method="DOP853", rtol=1e-11, atol=atol, t_eval=t_eval)
    assert sol.success
    for k, t in enumerate(t_eval):
        y, st = sol.y[:, k], truth.nav_state(t)
        dp = earth.ned_offset(y[0], y[1], y[2], st.lat_rad, st.lon_rad, st.alt_m)
        att = rotation.dcm_to_rotvec(rotation.quat_to_dcm(y[6:]) @ st.C_b_n.T)
        assert np.abs(dp).max() < 1e-3
        assert np.abs(y[3:6] - st.vel_n_mps).max() < 1e-5
        assert np.abs(att).max() < 1e-7


@pytest.mark.parametrize("name", [*NAMES, "combo"])
def test_navigation_equations_driven_by_truth_imu_reproduce_truth(truths: dict[str, Truth], name: str) -> None:
    """Integrate lat, lon, h, v_n, q_b_n from ω_ib^b and f^b with the nav core's own Earth model."""
    assert_navigation_reproduces_truth(truths[name], [6.0, 11.0, 25.0, 41.0, 60.0])


def test_imu_increments_of_a_constant_rate(truths: dict[str, Truth]) -> None:
    for name, t0 in [("paper", 5.0), ("turn", 25.0)]:  # straight; steady part of the turn
        truth = truths[name]
        t0s = t0 + 0.01 * np.arange(20)
        dth, dv = truth.imu_increments(t0s, t0s + 0.01)
        mid = truth.state(t0s + 0.005)
        # Only Earth rate seen from the turning body varies (midpoint error ω''dt³/24 ≈ 3e-14 rad): relative
        # to the whole increment that is < 1e-10.
        for inc, rate in [(dth, mid.omega_ib_b_rps), (dv, mid.f_b_mps2)]:
            assert np.max(np.linalg.norm(inc - rate * 0.01, axis=1) / np.linalg.norm(inc, axis=1)) < 1e-9


@pytest.mark.parametrize("name", ["turn", "climb"])
def test_quadrature_converged(truths: dict[str, Truth], name: str) -> None:
    t0 = np.concatenate([np.arange(9.0, 14.0, 0.01), np.arange(38.0, 44.0, 0.01)])
    a6, b6 = truths[name].imu_increments(t0, t0 + 0.01)
    a12, b12 = truths[name].imu_increments(t0, t0 + 0.01, n_nodes=12)
    assert np.max(np.linalg.norm(a6 - a12, axis=1) / np.linalg.norm(a12, axis=1)) < 1e-12
    assert np.max(np.linalg.norm(b6 - b12, axis=1) / np.linalg.norm(b12, axis=1)) < 1e-12


def test_nav_state_and_bounds(truths: dict[str, Truth]) -> None:
    truth = truths["turn"]
    ns, s = truth.nav_state(20.0), truth.state(np.array([20.0]))
    assert ns.time_s == 20.0 and ns.lat_rad == s.lat_rad[0] and np.array_equal(ns.C_b_n, s.C_b_n[0])
    assert np.allclose(ns.C_b_n @ ns.C_b_n.T, np.eye(3), atol=1e-15) and not ns.bias_gyro_rps.any()
    assert np.allclose(rotation.dcm_to_euler(ns.C_b_n), s.euler_rad[0], atol=1e-14)
    with pytest.raises(ValueError):
        truth.state([60.5])
    with pytest.raises(ValueError):
        make_trajectory("loop")


def test_body_rate_is_the_dcm_derivative(truths: dict[str, Truth]) -> None:
    """[ω_nb^b ×] = C_n_b dC_b_n/dt, with dC_b_n/dt by complex step through Euler angles → DCM."""
    truth = truths["combo"]
    t = np.linspace(3.0, 30.0, 55)
    C_c = geo.euler_to_dcm(COMBO.euler_rad(t + 1e-20j))
    W = np.einsum("nji,njk->nik", truth.state(t).C_b_n, C_c.imag / 1e-20)
    assert np.allclose(W + W.transpose(0, 2, 1), 0.0, atol=1e-14)
    assert np.allclose(truth.state(t).omega_nb_b_rps, np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1), atol=1e-14)
