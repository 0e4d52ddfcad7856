"""GPS position and velocity H agree with finite differences taken through the filter's own error definition.

The truth is a :class:`NavState` with a true body rate ω; a noiseless fix is generated from it with a lever arm
(antenna position = truth displaced by C l, antenna velocity = v + C(ω×l)). The estimate is
``st.perturb(truth, δx)`` and uses the bias-corrected rate ω̂ = ω − δb_g, so the innovation y(δx) (predicted minus
measured) must satisfy y(ε δx) / ε → H δx, column by column, with zero clone columns.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from companion.nav import earth
from companion.nav import state as st
from companion.nav.config import FilterConfig, GpsConfig
from companion.nav.filter import ErrorStateFilter
from companion.nav.gps import gps_position, gps_velocity
from companion.nav.rotation import euler_to_dcm, rotvec_to_dcm, skew
from companion.nav.types import GpsFix, NavState

from .conftest import random_error, random_state

LEVER = (0.5, -0.2, 0.3)
CFG = GpsConfig(lever_arm_b_m=LEVER)
CASES = ["random", "pitch_up_89", "pitch_down_89", "heading_near_pi", "heading_near_minus_pi", "zero_velocity"]

# Finite-difference steps per error-state block: metres, m/s, rad, rad/s, m/s². Central differences cancel the
# even-order terms; these steps keep the odd ones and the round-off in latitude (≈1e-9 m) far below tolerance.
EPS = ((st.POS, 1e-2), (st.VEL, 1e-3), (st.ATT, 1e-5), (st.BG, 1e-5), (st.BA, 1e-4))


def _eps(k: int) -> float:
    for sl, e in EPS:
        if sl.start <= k < sl.stop:
            return e
    return 1e-3  # clone columns: any step, they must not move y


def _truth(case: str, rng: np.random.Generator) -> NavState:
    if case == "pitch_up_89":
        return random_state(rng, pitch_deg=89.0)
    if case == "pitch_down_89":
        return random_state(rng, pitch_deg=-89.0)
    s = random_state(rng)
    if case == "heading_near_pi":
        s.C_b_n = euler_to_dcm(0.2, -0.1, math.pi - 1e-7)
    elif case == "heading_near_minus_pi":
        s.C_b_n = euler_to_dcm(-0.3, 0.15, -math.pi + 1e-7)
    elif case == "zero_velocity":
        s.vel_n_mps = np.zeros(3)
    return s


def _fix(
    truth: NavState,
    omega_b: np.ndarray,
    *,
    dt_back: float = 0.0,
    accel_n: np.ndarray | None = None,
    vertical: bool = True,
    h_acc: float | None = None,
    v_acc: float | None = None,
    vel_acc: float | None = None,
    C_fix: np.ndarray | None = None,
    accel_pos: bool = False,
) -> GpsFix:
    """Noiseless antenna fix of ``truth`` taken ``dt_back`` seconds ago.

    The truth at the fix time is the current truth extrapolated back: position − v·dt_back (+ ½a·dt² when
    ``accel_pos``), velocity − a·dt_back, attitude ``C_fix`` (default: the current one).
    """
    a = np.zeros(3) if accel_n is None else np.asarray(accel_n, float)
    C = truth.C_b_n if C_fix is None else C_fix
    lever = np.asarray(LEVER, float)
    back = -truth.vel_n_mps * dt_back + (0.5 * a * dt_back**2 if accel_pos else 0.0)
    lat, lon, alt = earth.displace(truth.lat_rad, truth.lon_rad, truth.alt_m, back)
    lat, lon, alt = earth.displace(lat, lon, alt, C @ lever)
    vel = truth.vel_n_mps - a * dt_back + C @ np.cross(omega_b, lever)
    if not vertical:
        vel = vel.copy()
        vel[2] = np.nan
    return GpsFix(truth.time_s - dt_back, lat, lon, alt, vel, 3, h_acc, v_acc, vel_acc, num_sats=10)


def _y_pos(truth: NavState, fix: GpsFix, dx: np.ndarray, dt_back: float) -> np.ndarray:
    return gps_position(st.perturb(truth, dx[: st.N_CORE]), fix, CFG, dt_back).y


_FILTER_CFG = FilterConfig(gps=CFG)
F_B = np.array([0.5, -0.3, -9.8])  # true specific force [m/s²] (level-ish flight)


def _accel_n(nav: NavState, f_b_hat: np.ndarray) -> np.ndarray:
    """The back-extrapolation acceleration exactly as the Navigator passes it: ``f.accel_n_mps2()``, from the
    estimate's Ĉ and the bias-corrected specific force."""
    filt = ErrorStateFilter(_FILTER_CFG, nav)
    filt.ins.dt_s, filt.ins.dvel_c = 0.01, tuple((f_b_hat * 0.01).tolist())  # as a step would leave them
    assert np.allclose(filt.last_f_b_mps2, f_b_hat)
    return filt.accel_n_mps2()


def _y_vel(truth: NavState, fix: GpsFix, dx: np.ndarray, omega_b: np.ndarray, dt_back: float) -> np.ndarray:
    """Velocity innovation of the estimate truth ⊕ δx, its rate and specific force corrected by its own biases."""
    est = st.perturb(truth, dx[: st.N_CORE])
    accel = _accel_n(est, F_B - dx[st.BA])
    return gps_velocity(est, fix, CFG, dt_back, omega_b - dx[st.BG], accel).y


def _fd_jacobian(y_of_dx, n_rows: int) -> np.ndarray:
    """21-column central-difference Jacobian of y(δx) at δx = 0."""
    J = np.zeros((n_rows, st.N_STATE))
    for k in range(st.N_STATE):
        d = np.zeros(st.N_STATE)
        d[k] = _eps(k)
        J[:, k] = (y_of_dx(d) - y_of_dx(-d)) / (2.0 * d[k])
    return J


def _metric_tol(nav: NavState, fix: GpsFix) -> float:
    """The innovation's NED offset is taken in the curvilinear metric at the estimate, so a position error also
    rescales that offset: cross terms of |offset|·(1 + |tan lat|)/R (≈1e-7 per metre of offset)."""
    sep = float(
        np.linalg.norm(earth.ned_offset(fix.lat_rad, fix.lon_rad, fix.alt_m, nav.lat_rad, nav.lon_rad, nav.alt_m))
    )
    return 2.0 * sep * (1.0 + abs(math.tan(nav.lat_rad))) / earth.B_M


def _assert_H(fd: np.ndarray, H: np.ndarray, what: str, metric_tol: float = 0.0) -> None:
    assert H.shape == fd.shape == (fd.shape[0], st.N_STATE)
    np.testing.assert_array_equal(H[:, st.N_CORE :], 0.0, err_msg=f"{what}: clone columns")
    tol = 1e-7 + metric_tol + 1e-6 * np.abs(H)
    bad = np.abs(fd - H) > tol
    assert not bad.any(), f"{what}: columns {sorted({int(k) for k in np.nonzero(bad)[1]})}\nfd=\n{fd}\nH=\n{H}"


def _assert_linear(y_over_eps: np.ndarray, H: np.ndarray, dx: np.ndarray) -> None:
    """y(ε δx)/ε = H δx + O(ε): checked relative to Σ|H_ij δx_j| (second-order terms are ≈ ε·|φ| of it)."""
    scale = np.abs(H) @ np.abs(dx) + 1e-12
    err = np.abs(y_over_eps - H @ dx) / scale
    assert np.max(err) < 1e-3, (y_over_eps, H @ dx)


def _random_dx(rng: np.random.Generator) -> np.ndarray:
    return random_error(rng, clone=True)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("dt_back", [0.0, 0.2])
def test_gps_position_H_matches_finite_differences(case: str, dt_back: float) -> None:
    rng = np.random.default_rng(zlib.crc32(f"pos/{case}/{dt_back}".encode()))
    for _ in range(3):
        truth = _truth(case, rng)
        omega = rng.normal(0, 0.3, 3)
        fix = _fix(truth, omega, dt_back=dt_back)
        zero = np.zeros(st.N_STATE)
        meas = gps_position(truth, fix, CFG, dt_back)
        # Fix built by the same first-order back-extrapolation the prediction uses: zero innovation at δx = 0.
        np.testing.assert_allclose(meas.y, 0.0, atol=1e-6)
        np.testing.assert_allclose(_y_pos(truth, fix, zero, dt_back), meas.y, atol=0.0)
        fd = _fd_jacobian(lambda d, truth=truth, fix=fix: _y_pos(truth, fix, d, dt_back), 3)
        _assert_H(fd, meas.H, f"gps_pos {case}", _metric_tol(truth, fix))
        np.testing.assert_array_equal(meas.H[:, st.VEL], -dt_back * np.eye(3))
        # y(ε δx)/ε → H δx for a joint random perturbation (second-order terms ∝ ε).
        dx = _random_dx(rng)
        eps = 1e-3
        _assert_linear(_y_pos(truth, fix, eps * dx, dt_back) / eps, meas.H, dx)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("vertical", [True, False])
@pytest.mark.parametrize("dt_back", [0.0, 0.2])
def test_gps_velocity_H_matches_finite_differences(case: str, vertical: bool, dt_back: float) -> None:
    rng = np.random.default_rng(zlib.crc32(f"vel/{case}/{vertical}/{dt_back}".encode()))
    rows = 3 if vertical else 2
    for _ in range(3):
        truth = _truth(case, rng)
        omega = rng.normal(0, 0.3, 3)
        accel = _accel_n(truth, F_B)
        fix = _fix(truth, omega, dt_back=dt_back, accel_n=accel, vertical=vertical)
        meas = gps_velocity(truth, fix, CFG, dt_back, omega, accel)
        assert meas.y.shape == (rows,) and meas.H.shape == (rows, st.N_STATE) and meas.R.shape == (rows, rows)
        np.testing.assert_allclose(meas.y, 0.0, atol=1e-12)
        zero = np.zeros(st.N_STATE)
        np.testing.assert_allclose(_y_vel(truth, fix, zero, omega, dt_back), meas.y, atol=1e-15)
        fd = _fd_jacobian(lambda d, truth=truth, fix=fix, w=omega: _y_vel(truth, fix, d, w, dt_back), rows)
        # â also carries the gravity gradient, |∂g/∂h|·dt_back ≈ 6e-7 per metre: negligible and not modelled.
        _assert_H(fd, meas.H, f"gps_vel {case}", 2.0 * 3.1e-6 * dt_back)
        dx = _random_dx(rng)
        eps = 1e-3
        _assert_linear(_y_vel(truth, fix, eps * dx, omega, dt_back) / eps, meas.H, dx)


def test_gps_velocity_without_vertical_is_the_horizontal_rows() -> None:
    rng = np.random.default_rng(11)
    truth = random_state(rng)
    omega = rng.normal(0, 0.3, 3)
    full = gps_velocity(truth, _fix(truth, omega), CFG, 0.0, omega, np.zeros(3))
    horiz = gps_velocity(truth, _fix(truth, omega, vertical=False), CFG, 0.0, omega, np.zeros(3))
    assert horiz.y.shape == (2,) and np.all(np.isfinite(horiz.y))
    np.testing.assert_array_equal(horiz.H, full.H[:2])
    np.testing.assert_array_equal(horiz.y, full.y[:2])


def test_wrong_H_column_is_detected() -> None:
    """The comparison is sharp: a body-frame lever arm in the attitude column, or a missing gyro-bias column,
    is caught by the same finite differences and tolerance."""
    rng = np.random.default_rng(5)
    truth = random_state(rng)
    omega = np.array([0.3, -0.2, 0.4])
    fix = _fix(truth, omega)
    pos = gps_position(truth, fix, CFG, 0.0)
    fd_pos = _fd_jacobian(lambda d: _y_pos(truth, fix, d, 0.0), 3)
    _assert_H(fd_pos, pos.H, "gps_pos", _metric_tol(truth, fix))
    H_bad = pos.H.copy()
    H_bad[:, st.ATT] = skew(np.asarray(LEVER))  # forgot to rotate the lever arm into n
    with pytest.raises(AssertionError, match="columns \\[6, 7, 8\\]"):
        _assert_H(fd_pos, H_bad, "gps_pos", _metric_tol(truth, fix))

    vel = gps_velocity(truth, fix, CFG, 0.0, omega, _accel_n(truth, F_B))
    fd_vel = _fd_jacobian(lambda d: _y_vel(truth, fix, d, omega, 0.0), 3)
    _assert_H(fd_vel, vel.H, "gps_vel")
    H_bad = vel.H.copy()
    H_bad[:, st.BG] = -H_bad[:, st.BG]  # sign of δb_g in ω̂ = ω − δb_g
    with pytest.raises(AssertionError, match="columns \\[9, 10, 11\\]"):
        _assert_H(fd_vel, H_bad, "gps_vel")


def test_back_extrapolation_residual_is_second_order() -> None:
    """With a truth that accelerates, the first-order back-extrapolation leaves y(0) = −½ a dt² (position)."""
    rng = np.random.default_rng(21)
    truth = random_state(rng)
    omega = np.zeros(3)  # no lever-arm rotation over dt_back: isolate the extrapolation order
    accel = np.array([2.0, -1.0, 0.5])
    res = []
    for dt in (0.4, 0.2, 0.1):
        fix = _fix(truth, omega, dt_back=dt, accel_n=accel, accel_pos=True)
        y = gps_position(truth, fix, CFG, dt).y
        np.testing.assert_allclose(y, -0.5 * accel * dt**2, atol=1e-6)
        res.append(np.linalg.norm(y))
    assert res[0] / res[1] == pytest.approx(4.0, rel=1e-3)
    assert res[1] / res[2] == pytest.approx(4.0, rel=1e-3)


def test_back_extrapolation_with_rotation_is_bounded() -> None:
    """A rotating vehicle: the prediction uses today's attitude for the lever arm, an O(|ω×l| dt) residual."""
    rng = np.random.default_rng(22)
    for _ in range(10):
        truth = random_state(rng)
        omega = rng.normal(0, 0.5, 3)
        accel = rng.normal(0, 2, 3)
        dt = 0.3
        C_fix = truth.C_b_n @ rotvec_to_dcm(-omega * dt)
        fix = _fix(truth, omega, dt_back=dt, accel_n=accel, accel_pos=True, C_fix=C_fix)
        y = gps_position(truth, fix, CFG, dt).y
        bound = 0.5 * np.linalg.norm(accel) * dt**2 + np.linalg.norm(np.cross(omega, LEVER)) * dt * 1.1 + 1e-6
        assert np.linalg.norm(y) <= bound


def test_measurement_noise_from_receiver_accuracy_or_config() -> None:
    rng = np.random.default_rng(3)
    truth = random_state(rng)
    omega = rng.normal(0, 0.3, 3)
    cfg = GpsConfig(lever_arm_b_m=LEVER, sigma_pos_ne_m=3.7, sigma_pos_d_m=1.0, sigma_vel_mps=0.1)
    # Configured sigmas when the receiver reports none.
    fix = _fix(truth, omega)
    np.testing.assert_allclose(gps_position(truth, fix, cfg, 0.0).R, np.diag([3.7**2, 3.7**2, 1.0**2]))
    np.testing.assert_allclose(gps_velocity(truth, fix, cfg, 0.0, omega, np.zeros(3)).R, 0.01 * np.eye(3))
    # Reported accuracies above the floor are used as they are.
    fix = _fix(truth, omega, h_acc=2.0, v_acc=1.5, vel_acc=0.2)
    np.testing.assert_allclose(gps_position(truth, fix, cfg, 0.0).R, np.diag([4.0, 4.0, 2.25]))
    np.testing.assert_allclose(gps_velocity(truth, fix, cfg, 0.0, omega, np.zeros(3)).R, 0.04 * np.eye(3))
    # Optimistic accuracies are floored at min_sigma (0.3 m, 0.05 m/s).
    fix = _fix(truth, omega, h_acc=0.01, v_acc=0.02, vel_acc=0.001, vertical=False)
    np.testing.assert_allclose(gps_position(truth, fix, cfg, 0.0).R, np.diag([0.09, 0.09, 0.09]))
    R_vel = gps_velocity(truth, fix, cfg, 0.0, omega, np.zeros(3)).R
    np.testing.assert_allclose(R_vel, 0.05**2 * np.eye(2))


def test_antimeridian_fix() -> None:
    """Truth just west of ±180°, the antenna east of it with the longitude wrapped as a receiver reports it."""
    rng = np.random.default_rng(8)
    truth = random_state(rng)
    truth.lon_rad = math.pi - 1e-8
    truth.C_b_n = euler_to_dcm(0.0, 0.0, math.pi / 2)  # nose east: the lever arm's x crosses the meridian
    omega = rng.normal(0, 0.3, 3)
    fix = _fix(truth, omega)
    assert fix.lon_rad > math.pi
    wrapped = GpsFix(fix.time_s, fix.lat_rad, fix.lon_rad - 2 * math.pi, fix.alt_m, fix.vel_n_mps)
    meas = gps_position(truth, wrapped, CFG, 0.0)
    np.testing.assert_allclose(meas.y, 0.0, atol=1e-6)
    fd = _fd_jacobian(lambda d: _y_pos(truth, wrapped, d, 0.0), 3)
    _assert_H(fd, meas.H, "gps_pos antimeridian", _metric_tol(truth, wrapped))


def test_time_uncertainty_makes_time_shifted_fixes_consistent() -> None:
    """A fix whose real time is off its stamp by δt ~ N(0, σ_t), in flight at velocity v with acceleration a, is
    off by v δt and a δt: with ``time_sd_s`` = σ_t the mean NIS (no filter uncertainty) is the measurement's
    dimension; without it, several times that."""
    rng = np.random.default_rng(11)
    truth = random_state(rng)
    truth.vel_n_mps = np.array([6.0, -4.0, 1.0])
    accel_n = np.array([3.0, 4.5, -1.0])  # a turn's centripetal acceleration and a climb
    s_pos, s_vel, s_t = 0.5, 0.1, 0.1
    nis: dict[float, list[float]] = {0.0: [], s_t: []}
    for _ in range(4000):
        dt = rng.normal(0.0, s_t)
        dr = truth.vel_n_mps * dt + rng.normal(0.0, s_pos, 3)
        lat, lon, alt = earth.displace(truth.lat_rad, truth.lon_rad, truth.alt_m, dr)
        vel = truth.vel_n_mps + accel_n * dt + rng.normal(0.0, s_vel, 3)
        fix = GpsFix(truth.time_s, lat, lon, alt, vel, 3, s_pos, s_pos, s_vel)
        for sd in nis:
            cfg = GpsConfig(min_sigma_pos_m=0.0, min_sigma_vel_mps=0.0, time_sd_s=sd)
            for m in (gps_position(truth, fix, cfg, 0.0), gps_velocity(truth, fix, cfg, 0.0, np.zeros(3), accel_n)):
                nis[sd].append(float(m.y @ np.linalg.solve(m.R, m.y)))
    assert np.mean(nis[s_t]) == pytest.approx(3.0, rel=0.06)
    assert np.mean(nis[0.0]) > 5 * 3.0
    # σ_t = 0 leaves R as the receiver's alone
    cfg = GpsConfig(time_sd_s=0.0)
    fix = GpsFix(truth.time_s, truth.lat_rad, truth.lon_rad, truth.alt_m, truth.vel_n_mps, 3, 2.0, 3.0, 0.2)
    np.testing.assert_array_equal(gps_velocity(truth, fix, cfg, 0.0, np.zeros(3), accel_n).R, 0.2**2 * np.eye(3))
