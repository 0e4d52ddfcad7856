"""The filter's error definition (estimate minus truth, see the package docstring) and the error-state model.

Index layout of the error state: ``dr_n`` 0:3, ``dv_n`` 3:6, ``phi`` 6:9, ``dbg`` 9:12, ``dba`` 12:15, then
stochastic clones of the position and attitude errors at past camera frames, six states each: slot 0 (the
keyframe of the single-pair mode) ``dr_n`` 15:18, ``phi`` 18:21; slot i at 15 + 6i (the sliding window).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from . import earth
from .rotation import dcm_to_rotvec, rotvec_to_dcm, skew
from .types import NavState

POS, VEL, ATT, BG, BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
CPOS, CATT = slice(15, 18), slice(18, 21)
HEADING = ATT.start + 2  # φ_D, the rotation error about down: the heading error
N_CORE = 15
N_STATE = 21  # the core and one clone: the single-pair layout

Array = NDArray[np.float64]


def n_state(n_clones: int) -> int:
    """Size of the error state with ``n_clones`` clone slots."""
    return N_CORE + 6 * n_clones


def clone_slices(slot: int) -> tuple[slice, slice]:
    """(position, attitude) error indices of clone ``slot``; slot 0 is (CPOS, CATT)."""
    a = N_CORE + 6 * slot
    return slice(a, a + 3), slice(a + 3, a + 6)


EYE3 = np.eye(3)  # read-only: np.eye is a Python-level call, and these run for every measurement
EYE3.setflags(write=False)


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


# A heading-error variance at or above this [rad²] is a placeholder: tilt only, the heading unknown (navigator)
PLACEHOLDER_HEADING_VAR = 1.0


def reset_jacobian(phi_hat: Array, heading_placeholder: bool = False) -> Array:
    """G of the ESKF reset for the attitude block: φ⁺ ≈ (I + ½[φ̂×]) (φ − φ̂) (BCH to first order).

    ``heading_placeholder``: the tilt rows get no heading term. BCH to first order holds for small angles; a
    heading error of any size (σ of radians, uncorrelated) times ½φ̂ would put variance into the tilt that no
    error has: a correction of the tilt about north and east rotates the attitude about those axes, whatever
    its heading."""
    G = EYE3 + 0.5 * skew(phi_hat)
    if heading_placeholder:
        G[0, 2] = G[1, 2] = 0.0
    return G


# The structurally non-zero entries of F, by row: the columns error_dynamics fills in rows 0–8 (the bias rows
# 9–14 are zero), in the order of its flat tuple of values. Columns: dr_n 0–2, dv_n 3–5, φ 6–8, δb_g 9–11,
# δb_a 12–14. Only dr_E's own rate depends on dr_E (longitude enters neither ω_ie, ω_en nor g), and [f^n×] and
# −[ω_in×] have zero diagonals.
_F_COLS = (
    # position rows: F_rr | F_rv = I
    (0, 2, 3),  # dr_N: F_rr[N, N], F_rr[N, D] | F_rv[N, N]
    (0, 1, 2, 4),  # dr_E: F_rr[E, N], F_rr[E, E], F_rr[E, D] | F_rv[E, E]
    (5,),  # dr_D: F_rv[D, D]
    # velocity rows: F_vr (columns N, D) | F_vv | F_vφ = [f^n×] | F_vba = −C
    (0, 2, 3, 4, 5, 7, 8, 12, 13, 14),  # dv_N
    (0, 2, 3, 4, 5, 6, 8, 12, 13, 14),  # dv_E
    (0, 2, 3, 4, 6, 7, 12, 13, 14),  # dv_D: F_vv[D, D] is zero
    # attitude rows: F_φr (columns N, D) | F_φv | F_φφ = −[ω_in×] | F_φbg = C
    (0, 2, 4, 7, 8, 9, 10, 11),  # φ_N
    (0, 2, 3, 6, 8, 9, 10, 11),  # φ_E
    (0, 2, 4, 6, 7, 9, 10, 11),  # φ_D
)
_F_FLAT = np.array([r * N_CORE + c for r, cols in enumerate(_F_COLS) for c in cols])  # flat indices into F


def error_dynamics(state: NavState, f_b_mps2: Sequence[float]) -> Array:
    """Continuous-time error-state matrix F (15×15), δẋ = F δx, for the error definition above.

    Unlike the paper's eq. 13–14 this keeps Earth rate, transport rate, Coriolis, the gravity gradient and the
    IMU biases (docs/design.md §3.4). Position errors are metres in NED, so the paper's B of eq. 15 becomes identity.

    Blocks (δlat = dr_N / r_M, δh = −dr_D; D_* are partials of ω_ie, ω_en, g by position and velocity):
    F_rr, F_rv = I; F_vr = [v×](2 D_ie + D_en,r) + D_g, F_vv = −[(2ω_ie + ω_en)×] + [v×] D_en,v, F_vφ = [f^n×],
    F_vba = −C; F_φr = D_ie + D_en,r, F_φv = D_en,v, F_φφ = −[ω_in×], F_φbg = C. Written element by element in
    floats: it runs at the covariance rate and numpy's per-call cost dominates on 3×3 blocks. The body rate does
    not enter: with φ in the navigation frame, the gyro error reaches φ̇ only through C δb_g. The same matrix
    assembled block by block, which tests/test_fast_paths.py proves equal to this one, is
    :func:`companion.nav.reference.error_dynamics_reference`; the derivation is in docs/derivations.md.
    """
    lat, h = state.lat_rad, state.alt_m
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = state.C_b_n.tolist()
    vn, ve, vd = state.vel_n_mps.tolist()
    f0, f1, f2 = f_b_mps2  # f^n = C f^b on floats
    fn, fe, fd = c00 * f0 + c01 * f1 + c02 * f2, c10 * f0 + c11 * f1 + c12 * f2, c20 * f0 + c21 * f1 + c22 * f2
    R_M, R_N = earth.radii(lat)
    dRM, dRN = earth.radii_dlat(lat)
    rm, rn = R_M + h, R_N + h
    sL, cL = math.sin(lat), math.cos(lat)
    tL = sL / cL
    Om = earth.OMEGA_IE_RPS
    wie0, wie2 = Om * cL, -Om * sL
    wen0, wen1, wen2 = ve / rn, -vn / rm, -ve * tL / rn
    # Column 0 (dr_N) and column 2 (dr_D) of D_ie and D_en,r; their column 1 (dr_E) is zero.
    die0, die2 = (-Om * sL / rm, 0.0, -Om * cL / rm), (0.0, 0.0, 0.0)
    den0 = (-ve * dRN / rn**2 / rm, vn * dRM / rm**2 / rm, -ve * (1.0 / (cL * cL) / rn - tL * dRN / rn**2) / rm)
    den2 = (ve / rn**2, -vn / rm**2, -ve * tL / rn**2)  # −∂ω_en/∂h
    dg_dlat, dg_dh = earth.gravity_partials(lat, h)

    def v_cross(a0: float, a1: float, a2: float) -> tuple[float, float, float]:
        return ve * a2 - vd * a1, vd * a0 - vn * a2, vn * a1 - ve * a0

    vr0 = v_cross(2.0 * die0[0] + den0[0], 2.0 * die0[1] + den0[1], 2.0 * die0[2] + den0[2])
    vr2 = v_cross(2.0 * die2[0] + den2[0], 2.0 * die2[1] + den2[1], 2.0 * die2[2] + den2[2])
    k0, k1, k2 = 2.0 * wie0 + wen0, wen1, 2.0 * wie2 + wen2
    vv0 = v_cross(0.0, -1.0 / rm, 0.0)
    vv1 = v_cross(1.0 / rn, 0.0, -tL / rn)
    w0, w1, w2 = wie0 + wen0, wen1, wie2 + wen2
    ar0 = (die0[0] + den0[0], die0[1] + den0[1], die0[2] + den0[2])
    # Only the non-zero entries, row by row in the column order of _F_COLS above (one fancy-index assignment:
    # a nested 15×15 literal costs numpy four times as much to convert).
    F = np.zeros(N_CORE * N_CORE)
    # fmt: off
    F[_F_FLAT] = (
        # dr_N, dr_E, dr_D: position error rate (metric taken at the true position), then F_rv = I
        -vd / rm, vn / rm, 1.0,
        ve * (tL / rm - dRN / (rn * rm)), vn * (dRN / (rn * rm) - tL / rm) - vd / rn, ve / rn, 1.0,
        1.0,
        # velocity error rate: F_vr, F_vv, F_vφ = [f^n×], F_vba = −C
        vr0[0], vr2[0], vv0[0], k2 + vv1[0], -k1, -fd, fe, -c00, -c01, -c02,
        vr0[1], vr2[1], -k2 + vv0[1], vv1[1], k0, fd, -fn, -c10, -c11, -c12,
        vr0[2] + dg_dlat / rm, vr2[2] - dg_dh, k1 + vv0[2], -k0 + vv1[2], -fe, fn, -c20, -c21, -c22,
        # attitude error rate: φ̇ = −ω_in×φ + δω_in + C δb_g
        ar0[0], den2[0], 1.0 / rn, w2, -w1, c00, c01, c02,
        ar0[1], den2[1], -1.0 / rm, -w2, w0, c10, c11, c12,
        ar0[2], den2[2], -tL / rn, w1, -w0, c20, c21, c22,
        # biases: random walks (rows 9–14 stay zero)
    )
    # fmt: on
    return F.reshape(N_CORE, N_CORE)


def noise_input(state: NavState) -> Array:
    """G (15×12) mapping white noise [n_g, n_a, w_bg, w_ba] into the error rates."""
    G = np.zeros((N_CORE, 12))
    C = state.C_b_n
    G[ATT, 0:3] = -C
    G[VEL, 3:6] = C
    G[BG, 6:9] = np.eye(3)
    G[BA, 9:12] = np.eye(3)
    return G
