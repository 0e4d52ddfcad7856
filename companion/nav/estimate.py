"""One output epoch of the navigator: the corrected solution and its 1σ (:class:`Estimate`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import state as st
from .rotation import dcm_to_euler, euler_jacobian_rows

Array = NDArray[np.float64]


@dataclass(slots=True)  # read-only by convention (not frozen: a frozen __init__ costs 4×, at every output epoch)
class Estimate:
    """One output epoch: the corrected solution and its 1σ."""

    time_s: float
    lat_rad: float
    lon_rad: float
    alt_m: float
    vel_n_mps: Array
    C_b_n: Array
    euler_rad: Array  # roll, pitch, yaw
    omega_b_rps: Array  # bias-corrected body rate
    sd_pos_n_m: Array
    sd_vel_n_mps: Array
    sd_euler_rad: Array
    bias_gyro_rps: Array
    bias_accel_mps2: Array
    reset_counter: int
    # 1σ of the bias estimates (square roots of the covariance diagonal); NaN when not given (hand-made estimates)
    sd_bias_gyro_rps: Array = dataclasses.field(default_factory=lambda: np.full(3, np.nan))
    sd_bias_accel_mps2: Array = dataclasses.field(default_factory=lambda: np.full(3, np.nan))
    heading_known: bool = True  # False: tilt only, the heading a placeholder (Navigator.heading says why)


def estimate_of(f, reset_counter: int, heading_known: bool) -> Estimate:  # f: ErrorStateFilter
    """The filter's solution as an :class:`Estimate`: Euler angles and their σ (J P_φφ Jᵀ), the other σ from
    P's diagonal."""
    nav = f.nav
    P = f.P
    eul = dcm_to_euler(nav.C_b_n)
    # diag(J P_φφ Jᵀ) on floats: four times cheaper than numpy on 3×3 blocks (this runs at every output epoch)
    (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = P[st.ATT, st.ATT].tolist()
    var = [
        j0 * (p00 * j0 + p01 * j1 + p02 * j2) + j1 * (p10 * j0 + p11 * j1 + p12 * j2)
        + j2 * (p20 * j0 + p21 * j1 + p22 * j2)
        for j0, j1, j2 in euler_jacobian_rows(nav.C_b_n, eul)
    ]  # fmt: skip
    sd_eul = np.sqrt(var)
    d = np.sqrt(P.diagonal()[: st.N_CORE])  # position, velocity, (attitude), gyro and accelerometer bias
    # No copies: the nominal state's arrays are replaced, never modified in place, so these stay valid.
    return Estimate(
        nav.time_s,
        nav.lat_rad,
        nav.lon_rad,
        nav.alt_m,
        nav.vel_n_mps,
        nav.C_b_n,
        np.array(eul),
        f.last_omega_ib_b_rps,
        d[st.POS],
        d[st.VEL],
        sd_eul,
        nav.bias_gyro_rps,
        nav.bias_accel_mps2,
        reset_counter,
        d[st.BG],
        d[st.BA],
        heading_known,
    )
