"""Textbook forms of the per-sample fast paths, as readable numpy, each with the equations it implements.

The fast paths (:func:`companion.nav.state.error_dynamics`, :meth:`companion.nav.strapdown.Strapdown.step`,
:func:`companion.nav.strapdown._rotate`, :func:`companion.nav.rotation.euler_jacobian_rows`) are written on
Python floats because numpy's per-call cost dominates on 3-vectors; they are hard to read. The functions here
compute the same quantities the way a textbook writes them, and ``tests/test_fast_paths.py`` proves each fast
path equal to its form here. Nothing in the service calls this module. Derivations: ``docs/derivations.md``.

References: P. D. Groves, *Principles of GNSS, Inertial, and Multisensor Integrated Navigation Systems*, 2nd ed.
(2013), §5.4 (local-navigation-frame mechanization) and ch. 14 (the local-navigation-frame INS error model);
P. G. Savage, "Strapdown inertial navigation integration algorithm design", parts 1 and 2, J. Guidance, Control,
and Dynamics 21(1–2), 1998 (two-sample coning and sculling).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import earth
from .rotation import rotvec_to_dcm, skew
from .state import ATT, BA, BG, N_CORE, POS, VEL
from .types import NavState

Array = NDArray[np.float64]


def nav_rates(state: NavState, omega_ib_b_rps: Array, f_b_mps2: Array) -> dict[str, Array | float]:
    """Continuous-time navigation equations in local-level NED: the time derivatives of (lat, lon, h, v_n) and
    the rates of C_b_n (Groves §5.4; the paper's model without its eq. 13 simplifications).

    Returns ``lat_dot, lon_dot, h_dot, vel_dot`` and ``omega_in_n`` so that
    dC_b_n/dt = C_b_n [ω_ib^b×] − [ω_in^n×] C_b_n, and v̇ = C_b_n f^b − (2ω_ie + ω_en) × v + g.
    """
    lat, h, v = state.lat_rad, state.alt_m, state.vel_n_mps
    R_M, R_N = earth.radii(lat)
    w_ie = earth.earth_rate_n(lat)
    w_en = earth.transport_rate_n(lat, h, v)
    f_n = state.C_b_n @ f_b_mps2
    g_n = np.array([0.0, 0.0, earth.gravity(lat, h)])
    vel_dot = f_n - np.cross(2.0 * w_ie + w_en, v) + g_n
    return {
        "lat_dot": v[0] / (R_M + h),
        "lon_dot": v[1] / ((R_N + h) * math.cos(lat)),
        "h_dot": -v[2],
        "vel_dot": vel_dot,
        "omega_in_n": w_ie + w_en,
        "omega_ib_b": np.asarray(omega_ib_b_rps, float),
    }


# -- error dynamics ------------------------------------------------------------------------------------------


def error_dynamics_reference(state: NavState, f_b_mps2: Sequence[float]) -> Array:
    """F (15×15) of δẋ = F δx for the error state of :mod:`companion.nav.state`, block by block.

    Position error is in metres, dr_n = T δp with p = (lat, lon, h) and the metric T = diag(R_M+h, (R_N+h)cos lat,
    −1) at the true position; so δṙ = Ṫ δp + T δṗ gives F_rr = Ṫ T⁻¹ + T (∂ṗ/∂p) T⁻¹ and F_rv = T ∂ṗ/∂v = I.
    With D_ie = ∂ω_ie/∂p T⁻¹, D_en,r = ∂ω_en/∂p T⁻¹, D_en,v = ∂ω_en/∂v and D_g = ∂g/∂p T⁻¹ (Groves ch. 14, there
    with curvilinear position errors and the attitude error of the opposite sign):

        F_vr = [v×](2 D_ie + D_en,r) + D_g      F_vv = −[(2ω_ie + ω_en)×] + [v×] D_en,v
        F_vφ = [f^n×]                            F_vba = −C_b_n
        F_φr = D_ie + D_en,r                     F_φv = D_en,v
        F_φφ = −[ω_in×]                          F_φbg = C_b_n

    and zero bias rows (random walks). Derivation: ``docs/derivations.md`` (F).
    """
    lat, h = state.lat_rad, state.alt_m
    v = np.asarray(state.vel_n_mps, float)
    vn, ve, vd = v
    C = state.C_b_n
    f_n = C @ np.asarray(f_b_mps2, float)
    R_M, R_N = earth.radii(lat)
    dR_M, dR_N = earth.radii_dlat(lat)
    rm, rn = R_M + h, R_N + h
    sL, cL, tL = math.sin(lat), math.cos(lat), math.tan(lat)
    Om = earth.OMEGA_IE_RPS

    # Position p = (lat, lon, h), its rate ṗ(p, v) and the metric T (dr_n = T δp).
    p_dot = np.array([vn / rm, ve / (rn * cL), -vd])
    T = np.diag([rm, rn * cL, -1.0])
    T_inv = np.diag([1.0 / rm, 1.0 / (rn * cL), -1.0])
    dT_dt = np.diag([dR_M * p_dot[0] + p_dot[2], (dR_N * p_dot[0] + p_dot[2]) * cL - rn * sL * p_dot[0], 0.0])
    dpdot_dp = np.array(
        [
            [-vn * dR_M / rm**2, 0.0, -vn / rm**2],
            [-ve * (dR_N * cL - rn * sL) / (rn * cL) ** 2, 0.0, -ve / (rn**2 * cL)],
            [0.0, 0.0, 0.0],
        ]
    )
    dpdot_dv = np.array([[1.0 / rm, 0.0, 0.0], [0.0, 1.0 / (rn * cL), 0.0], [0.0, 0.0, -1.0]])

    # Earth rate ω_ie = Ω (cos lat, 0, −sin lat), transport rate ω_en = (v_E/r_N, −v_N/r_M, −v_E tan lat/r_N)
    # and gravity g = (0, 0, g(lat, h)), with their partials by p and v.
    w_ie = earth.earth_rate_n(lat)
    w_en = earth.transport_rate_n(lat, h, v)
    dwie_dp = np.array([[-Om * sL, 0.0, 0.0], [0.0, 0.0, 0.0], [-Om * cL, 0.0, 0.0]])
    dwen_dp = np.array(
        [
            [-ve * dR_N / rn**2, 0.0, -ve / rn**2],
            [vn * dR_M / rm**2, 0.0, vn / rm**2],
            [-ve * (1.0 / (cL * cL * rn) - tL * dR_N / rn**2), 0.0, ve * tL / rn**2],
        ]
    )
    D_env = np.array([[0.0, 1.0 / rn, 0.0], [-1.0 / rm, 0.0, 0.0], [0.0, -tL / rn, 0.0]])
    dg_dlat, dg_dh = earth.gravity_partials(lat, h)
    dg_dp = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [dg_dlat, 0.0, dg_dh]])
    D_ie, D_enr, D_g = dwie_dp @ T_inv, dwen_dp @ T_inv, dg_dp @ T_inv

    F = np.zeros((N_CORE, N_CORE))
    F[POS, POS] = dT_dt @ T_inv + T @ dpdot_dp @ T_inv
    F[POS, VEL] = T @ dpdot_dv
    F[VEL, POS] = skew(v) @ (2.0 * D_ie + D_enr) + D_g
    F[VEL, VEL] = -skew(2.0 * w_ie + w_en) + skew(v) @ D_env
    F[VEL, ATT] = skew(f_n)
    F[VEL, BA] = -C
    F[ATT, POS] = D_ie + D_enr
    F[ATT, VEL] = D_env
    F[ATT, ATT] = -skew(w_ie + w_en)
    F[ATT, BG] = C
    return F


def covariance_step_reference(P: Array, F: Array, gqg: Array, dt: float, n_core: int = N_CORE) -> Array:
    """One covariance step over ``dt`` with Φ = I + FΔt + ½(FΔt)² on the first ``n_core`` states (the others,
    the clone, are constants) and the trapezoidal discrete noise Q_d = ½(Φ Q Φᵀ + Q)Δt, Q = G Q_c Gᵀ the diagonal
    ``gqg``: P⁺ = Φ_full P Φ_fullᵀ + Q_d. Derivation: ``docs/derivations.md`` (Q_d)."""
    n = P.shape[0]
    Phi = np.eye(n)
    Phi[:n_core, :n_core] += F * dt + 0.5 * (F * dt) @ (F * dt)
    Q = np.zeros((n, n))
    Q[:n_core, :n_core] = np.diag(gqg)
    return Phi @ P @ Phi.T + 0.5 * (Phi @ Q @ Phi.T + Q) * dt


# -- strapdown step --------------------------------------------------------------------------------------


def attitude_update_reference(r: Array, C_b_n: Array, c: Array) -> Array:
    """C⁺ = exp([r×]) C exp([c×]): the body rotation c on the right, the navigation-frame rotation r on the left
    (Groves §5.4.1, with exact exponentials where the fast path composes them to third order, see
    ``docs/derivations.md`` (BCH))."""
    return rotvec_to_dcm(np.asarray(r, float)) @ C_b_n @ rotvec_to_dcm(np.asarray(c, float))


@dataclass(frozen=True)
class StrapdownHistory:
    """What one step of the mechanization keeps for the next: the previous bias-corrected increments (None after
    a reset) and the previous velocity (None after a reset)."""

    dtheta_b_rad: Array | None = None
    dvel_b_mps: Array | None = None
    vel_n_mps: Array | None = None


def strapdown_step_reference(
    s: NavState,
    dtheta_b_rad: Array,
    dvel_b_mps: Array,
    dt_s: float,
    from_rates: bool,
    hist: StrapdownHistory,
) -> tuple[NavState, StrapdownHistory]:
    """One interval of :meth:`companion.nav.strapdown.Strapdown.step` in vector form (without its periodic
    re-orthonormalization). Returns the new state and the history for the next step.

    1. Remove the bias estimates: Δθ = Δθ̃ − b_g dt, Δv = Δṽ − b_a dt.
    2. Body-frame corrections (Savage, part 1 and 2): rotation of Δv, ½ Δθ × Δv; from true increments, with the
       previous interval's (Δθ₋, Δv₋), the two-sample coning c = Δθ + (Δθ₋ × Δθ)/12 and sculling
       (Δθ₋ × Δv + Δv₋ × Δθ)/12.
    3. Velocity (Groves §5.4.3): Earth terms at the interval midpoint with the velocity extrapolated from the
       previous interval, v_mid = 1.5 v − 0.5 v₋, h_mid = h − ½ v_D,mid dt;
       v⁺ = v + (I − ½[ω_in dt×]) C Δv_b + (g − (2ω_ie + ω_en) × v_mid) dt.
    4. Position (Groves §5.4.4): trapezoidal velocity, height first, then latitude, then longitude.
    5. Attitude (Groves §5.4.1): C⁺ = exp([r×]) C exp([c×]), r = −ω_in dt at the mean of the old and new
       position and velocity.
    """
    dt = dt_s
    th = np.asarray(dtheta_b_rad, float) - s.bias_gyro_rps * dt
    dv = np.asarray(dvel_b_mps, float) - s.bias_accel_mps2 * dt
    dv_b = dv + 0.5 * np.cross(th, dv)
    c = th.copy()
    if not from_rates and hist.dtheta_b_rad is not None:
        th_prev, dv_prev = hist.dtheta_b_rad, hist.dvel_b_mps
        assert dv_prev is not None
        c = c + np.cross(th_prev, th) / 12.0
        dv_b = dv_b + (np.cross(th_prev, dv) + np.cross(dv_prev, th)) / 12.0

    lat, lon, h = s.lat_rad, s.lon_rad, s.alt_m
    v = s.vel_n_mps
    v_mid = v if hist.vel_n_mps is None else 1.5 * v - 0.5 * hist.vel_n_mps
    h_mid = h - 0.5 * v_mid[2] * dt
    w_ie = earth.earth_rate_n(lat)
    w_en = earth.transport_rate_n(lat, h_mid, v_mid)
    dv_n = (np.eye(3) - 0.5 * skew((w_ie + w_en) * dt)) @ (s.C_b_n @ dv_b)
    g_n = np.array([0.0, 0.0, earth.gravity(lat, h_mid)])
    v1 = v + dv_n + (g_n - np.cross(2.0 * w_ie + w_en, v_mid)) * dt

    R_M, _ = earth.radii(lat)
    h1 = h - 0.5 * (v[2] + v1[2]) * dt
    h_avg = 0.5 * (h + h1)
    lat1 = lat + 0.5 * (v[0] + v1[0]) * dt / (R_M + h_avg)
    lat_avg = 0.5 * (lat + lat1)
    _, R_N1 = earth.radii(lat_avg)
    lon1 = lon + 0.5 * (v[1] + v1[1]) * dt / ((R_N1 + h_avg) * math.cos(lat_avg))

    v_avg = 0.5 * (v + v1)
    r = -(earth.earth_rate_n(lat_avg) + earth.transport_rate_n(lat_avg, h_avg, v_avg)) * dt
    C1 = attitude_update_reference(r, s.C_b_n, c)

    out = s.copy()
    out.lat_rad, out.lon_rad, out.alt_m = lat1, lon1, h1
    out.vel_n_mps = v1
    out.C_b_n = C1
    return out, StrapdownHistory(th, dv, v.copy())


# -- Euler-angle sigmas --------------------------------------------------------------------------------------


def euler_rate_matrix(roll: float, pitch: float, yaw: float) -> Array:
    """E with ω^n = E [roll_dot, pitch_dot, yaw_dot] for ZYX Euler angles (C_b_n = Rz(yaw) Ry(pitch) Rx(roll)):
    the roll axis is Rz Ry e_x, the pitch axis Rz e_y, the yaw axis e_z (``roll`` does not enter)."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    e = np.eye(3)
    return np.column_stack([Rz @ Ry @ e[0], Rz @ e[1], e[2]])


def euler_sigma_reference(euler: tuple[float, float, float], P_phi: Array) -> Array:
    """1σ of (roll, pitch, yaw) from the attitude-error covariance: sqrt(diag(J P_φφ Jᵀ)), J = −E⁻¹.

    With C_hat = exp(−[φ×]) C the estimate's frame is rotated by −φ in n, so the Euler angles move by
    −E⁻¹ φ to first order (singular at pitch ±90°, where E loses rank)."""
    J = -np.linalg.inv(euler_rate_matrix(*euler))
    return np.sqrt(np.diag(J @ P_phi @ J.T))
