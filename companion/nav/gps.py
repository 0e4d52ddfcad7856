"""GPS position and velocity measurements as pure (y, H, R) functions, with antenna lever arm.

y is predicted minus measured, so y ≈ H δx + noise with δx the filter's error (estimate minus truth).
A fix valid ``dt_back`` seconds before the current state is predicted by extrapolating back along the velocity.
A fix whose time is known only to 1σ ``GpsConfig.time_sd_s`` (a receiver's latency is not known exactly) is off by
the motion over that time: R gains σ_t² v vᵀ for the position and σ_t² a aᵀ for the velocity (a: the kinematic
acceleration), so a turn's velocities weigh as little as their time is worth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import earth
from .config import GpsConfig
from .rotation import skew
from .state import ATT, BA, BG, EYE3, N_STATE, POS, VEL
from .types import AidSource, GpsFix, NavState

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Measurement:
    source: AidSource
    time_s: float
    y: Array
    H: Array
    R: Array


def gps_position(nav: NavState, fix: GpsFix, cfg: GpsConfig, dt_back: float) -> Measurement:
    """Antenna position: p̂_ant = p̂ − v̂·dt_back + Ĉ l_b, compared in NED metres at the estimate."""
    C = nav.C_b_n
    lever_n = C @ np.asarray(cfg.lever_arm_b_m, float)
    pred_minus_nav = lever_n - nav.vel_n_mps * dt_back
    y = pred_minus_nav - earth.ned_offset(fix.lat_rad, fix.lon_rad, fix.alt_m, nav.lat_rad, nav.lon_rad, nav.alt_m)
    H = np.zeros((3, N_STATE))
    H[:, POS] = EYE3
    H[:, VEL] = -dt_back * EYE3
    H[:, ATT] = skew(lever_n)  # (Ĉ − C) l = [(C l)×] φ
    s_ne = cfg.sigma_pos_ne_m if fix.h_acc_m is None else max(fix.h_acc_m, cfg.min_sigma_pos_m)
    s_d = cfg.sigma_pos_d_m if fix.v_acc_m is None else max(fix.v_acc_m, cfg.min_sigma_pos_m)
    R = np.diag([s_ne**2, s_ne**2, s_d**2])
    if cfg.time_sd_s > 0.0:
        R += cfg.time_sd_s**2 * np.outer(nav.vel_n_mps, nav.vel_n_mps)
    return Measurement("gps_pos", fix.time_s, y, H, R)


def gps_velocity(
    nav: NavState, fix: GpsFix, cfg: GpsConfig, dt_back: float, omega_ib_b_rps: Array, accel_n_mps2: Array
) -> Measurement:
    """Antenna velocity v̂ + Ĉ(ω̂×l) (horizontal only when the receiver gives no vertical velocity)."""
    C = nav.C_b_n
    lever = np.asarray(cfg.lever_arm_b_m, float)
    (w0, w1, w2), (l0, l1, l2) = omega_ib_b_rps.tolist(), lever.tolist()
    rot_n = C @ np.array((w1 * l2 - w2 * l1, w2 * l0 - w0 * l2, w0 * l1 - w1 * l0))  # ω × l (np.cross costs 20×)
    pred = nav.vel_n_mps - accel_n_mps2 * dt_back + rot_n
    # â = Ĉ f̂ + g: its attitude and accelerometer-bias errors enter through the back-extrapolation.
    f_n = accel_n_mps2 - np.array([0.0, 0.0, earth.gravity(nav.lat_rad, nav.alt_m)])
    H = np.zeros((3, N_STATE))
    H[:, VEL] = EYE3
    H[:, ATT] = skew(rot_n) - dt_back * skew(f_n)
    H[:, BG] = C @ skew(lever)  # ω̂ = ω − δb_g ⇒ C(−δb_g × l) = C[l×] δb_g
    H[:, BA] = dt_back * C
    s = cfg.sigma_vel_mps if fix.vel_acc_mps is None else max(fix.vel_acc_mps, cfg.min_sigma_vel_mps)
    y = pred - fix.vel_n_mps
    rows = [0, 1, 2] if fix.has_vel_d else [0, 1]
    R = EYE3[: len(rows), : len(rows)] * s**2
    if cfg.time_sd_s > 0.0:
        a = accel_n_mps2[rows]
        R = R + cfg.time_sd_s**2 * np.outer(a, a)
    return Measurement("gps_vel", fix.time_s, y[rows], H[rows], R)
