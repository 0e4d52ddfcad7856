"""The filter's error definition (estimate minus truth, see the package docstring) and the error-state model.

Index layout of the error state (21): ``dr_n`` 0:3, ``dv_n`` 3:6, ``phi`` 6:9, ``dbg`` 9:12, ``dba`` 12:15, and a
stochastic clone of the position and attitude errors at the vision keyframe: ``dr_n`` 15:18, ``phi`` 18:21.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from . import earth
from .rotation import dcm_to_rotvec, rotvec_to_dcm, skew
from .types import NavState

POS, VEL, ATT, BG, BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
CPOS, CATT = slice(15, 18), slice(18, 21)
N_CORE = 15
N_STATE = 21

Array = NDArray[np.float64]


def error(est: NavState, truth: NavState) -> Array:
    """δx = est ⊖ truth (15 core states), exactly the filter's error definition."""
    dx = np.zeros(N_CORE)
    dx[POS] = earth.ned_offset(est.lat_rad, est.lon_rad, est.alt_m, truth.lat_rad, truth.lon_rad, truth.alt_m)
    dx[VEL] = est.vel_n_mps - truth.vel_n_mps
    # C_hat = exp(−[phi×]) C  ⇒  phi = −log(C_hat Cᵀ)
    dx[ATT] = -dcm_to_rotvec(est.C_b_n @ truth.C_b_n.T)
    dx[BG] = est.bias_gyro_rps - truth.bias_gyro_rps
    dx[BA] = est.bias_accel_mps2 - truth.bias_accel_mps2
    return dx


def perturb(truth: NavState, dx: Array) -> NavState:
    """est = truth ⊕ δx, the inverse of :func:`error` (to first order in position, exactly otherwise)."""
    lat, lon, alt = earth.displace(truth.lat_rad, truth.lon_rad, truth.alt_m, dx[POS])
    return NavState(
        truth.time_s,
        lat,
        lon,
        alt,
        truth.vel_n_mps + dx[VEL],
        rotvec_to_dcm(-dx[ATT]) @ truth.C_b_n,
        truth.bias_gyro_rps + dx[BG],
        truth.bias_accel_mps2 + dx[BA],
    )


def correct(est: NavState, dx_hat: Array) -> None:
    """Closed-loop correction in place: remove the estimated error δx̂ from the nominal state."""
    est.lat_rad, est.lon_rad, est.alt_m = earth.displace(est.lat_rad, est.lon_rad, est.alt_m, -dx_hat[POS])
    est.vel_n_mps = est.vel_n_mps - dx_hat[VEL]
    est.C_b_n = rotvec_to_dcm(dx_hat[ATT]) @ est.C_b_n
    est.bias_gyro_rps = est.bias_gyro_rps - dx_hat[BG]
    est.bias_accel_mps2 = est.bias_accel_mps2 - dx_hat[BA]


def reset_jacobian(phi_hat: Array) -> Array:
    """G of the ESKF reset for the attitude block: φ⁺ ≈ (I + ½[φ̂×]) (φ − φ̂) (BCH to first order)."""
    return np.eye(3) + 0.5 * skew(phi_hat)


def error_dynamics(state: NavState, f_b_mps2: Array, omega_ib_b_rps: Array) -> Array:
    """Continuous-time error-state matrix F (15×15), δẋ = F δx, for the error definition above.

    Unlike the paper's eq. 13–14 this keeps Earth rate, transport rate, Coriolis, the gravity gradient and the
    IMU biases (DESIGN §3.4). Position errors are metres in NED, so the paper's B of eq. 15 becomes identity.
    """
    lat, h, v = state.lat_rad, state.alt_m, state.vel_n_mps
    C = state.C_b_n
    vn, ve, vd = float(v[0]), float(v[1]), float(v[2])
    R_M, R_N = earth.radii(lat)
    dRM, dRN = earth.radii_dlat(lat)
    rm, rn = R_M + h, R_N + h
    sL, cL = math.sin(lat), math.cos(lat)
    tL = sL / cL
    Om = earth.OMEGA_IE_RPS
    w_ie = np.array([Om * cL, 0.0, -Om * sL])
    w_en = np.array([ve / rn, -vn / rm, -ve * tL / rn])
    w_in = w_ie + w_en
    f_n = C @ f_b_mps2

    # Partials of ω_ie, ω_en and g with respect to position error (columns: dr_N, dr_E, dr_D) and velocity.
    # δlat = dr_N / rm, δh = −dr_D.
    D_ie = np.zeros((3, 3))
    D_ie[:, 0] = np.array([-Om * sL, 0.0, -Om * cL]) / rm
    den_dlat = np.array([-ve * dRN / rn**2, vn * dRM / rm**2, -ve * (1.0 / (cL * cL) / rn - tL * dRN / rn**2)])
    den_dh = np.array([-ve / rn**2, vn / rm**2, ve * tL / rn**2])
    D_en_r = np.zeros((3, 3))
    D_en_r[:, 0] = den_dlat / rm
    D_en_r[:, 2] = -den_dh
    D_en_v = np.array([[0.0, 1.0 / rn, 0.0], [-1.0 / rm, 0.0, 0.0], [0.0, -tL / rn, 0.0]])
    dg_dlat, dg_dh = earth.gravity_partials(lat, h)
    D_g = np.zeros((3, 3))
    D_g[2, 0] = dg_dlat / rm
    D_g[2, 2] = -dg_dh

    F = np.zeros((N_CORE, N_CORE))
    # Position error rate (metric taken at the true position).
    F[0, 0] = -vd / rm
    F[0, 2] = vn / rm
    F[1, 0] = ve * (tL / rm - dRN / (rn * rm))
    F[1, 1] = vn * (dRN / (rn * rm) - tL / rm) - vd / rn
    F[1, 2] = ve / rn
    F[POS, VEL] = np.eye(3)
    # Velocity error rate.
    Vx = skew(v)
    F[VEL, POS] = Vx @ (2.0 * D_ie + D_en_r) + D_g
    F[VEL, VEL] = -skew(2.0 * w_ie + w_en) + Vx @ D_en_v
    F[VEL, ATT] = skew(f_n)
    F[VEL, BA] = -C
    # Attitude error rate: φ̇ = −ω_in×φ + δω_in + C δb_g.
    F[ATT, POS] = D_ie + D_en_r
    F[ATT, VEL] = D_en_v
    F[ATT, ATT] = -skew(w_in)
    F[ATT, BG] = C
    return F


def noise_input(state: NavState) -> Array:
    """G (15×12) mapping white noise [n_g, n_a, w_bg, w_ba] into the error rates."""
    G = np.zeros((N_CORE, 12))
    C = state.C_b_n
    G[ATT, 0:3] = -C
    G[VEL, 3:6] = C
    G[BG, 6:9] = np.eye(3)
    G[BA, 9:12] = np.eye(3)
    return G
