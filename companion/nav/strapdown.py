"""Strapdown mechanization in local-level NED on the WGS-84 Earth.

One step integrates an IMU interval (Δθ, Δv) with Earth rate, transport rate, Coriolis and normal gravity.
From true increments (an integrating IMU) the two-sample coning and sculling corrections are applied; from
rate samples (Δθ = ω·dt) only the velocity rotation term is.
"""

from __future__ import annotations

import math

import numpy as np

from . import earth
from .rotation import orthonormalize, rotvec_to_dcm
from .types import ImuSample, NavState


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross has a large fixed overhead for 3-vectors; this is the hot path.
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


class Strapdown:
    """Nominal-state integrator. Holds the previous increments needed by coning/sculling.

    The bias estimates in ``state`` are removed from every sample before integration.
    """

    __slots__ = ("_count", "_prev_dtheta", "_prev_dvel", "_prev_vel", "f_b_mps2", "omega_ib_b_rps", "state")

    def __init__(self, state: NavState) -> None:
        self.state = state
        self._prev_dtheta: np.ndarray | None = None
        self._prev_dvel: np.ndarray | None = None
        self._prev_vel: np.ndarray | None = None
        self._count = 0
        self.omega_ib_b_rps = np.zeros(3)  #: last bias-corrected angular rate
        self.f_b_mps2 = np.zeros(3)  #: last bias-corrected specific force

    def reset_history(self) -> None:
        """Forget the previous interval (after a gap or a state jump)."""
        self._prev_dtheta = None
        self._prev_dvel = None
        self._prev_vel = None

    def step(self, imu: ImuSample) -> None:
        """Advance the nominal state to ``imu.time_s``."""
        s = self.state
        dt = imu.dt_s
        dth = imu.dtheta_b_rad - s.bias_gyro_rps * dt
        dv = imu.dvel_b_mps - s.bias_accel_mps2 * dt
        self.omega_ib_b_rps = dth / dt
        self.f_b_mps2 = dv / dt

        # Body-frame corrections (two-sample coning and sculling, Savage).
        dv_b = dv + 0.5 * _cross(dth, dv)
        dth_c = dth
        if not imu.from_rates and self._prev_dtheta is not None:
            pth, pdv = self._prev_dtheta, self._prev_dvel
            dth_c = dth + _cross(pth, dth) / 12.0
            dv_b = dv_b + (_cross(pth, dv) + _cross(pdv, dth)) / 12.0
        self._prev_dtheta, self._prev_dvel = dth, dv

        lat, lon, h = s.lat_rad, s.lon_rad, s.alt_m
        v0 = s.vel_n_mps
        # Earth terms at the interval midpoint, velocity extrapolated from the previous interval.
        v_mid = v0 if self._prev_vel is None else 1.5 * v0 - 0.5 * self._prev_vel
        h_mid = h - 0.5 * v_mid[2] * dt
        R_M, R_N = earth.radii(lat)
        sL, cL = math.sin(lat), math.cos(lat)
        Om = earth.OMEGA_IE_RPS
        w_ie = np.array([Om * cL, 0.0, -Om * sL])
        rn, rm = R_N + h_mid, R_M + h_mid
        w_en = np.array([v_mid[1] / rn, -v_mid[0] / rm, -v_mid[1] * sL / cL / rn])
        w_in = w_ie + w_en
        C = s.C_b_n

        dv_sf_n = C @ dv_b - 0.5 * _cross(w_in * dt, C @ dv_b)
        g = earth.gravity(lat, h_mid)
        cor = _cross(2.0 * w_ie + w_en, v_mid)
        v1 = v0 + dv_sf_n + np.array([-cor[0], -cor[1], g - cor[2]]) * dt

        # Position: trapezoidal velocity, height first, then latitude, then longitude (Groves §5.4).
        h1 = h - 0.5 * (v0[2] + v1[2]) * dt
        h_avg = 0.5 * (h + h1)
        lat1 = lat + 0.5 * (v0[0] + v1[0]) * dt / (R_M + h_avg)
        lat_avg = 0.5 * (lat + lat1)
        R_M1, R_N1 = earth.radii(lat_avg)
        lon1 = lon + 0.5 * (v0[1] + v1[1]) * dt / ((R_N1 + h_avg) * math.cos(lat_avg))

        # Attitude: body rotation on the right, navigation-frame rotation (at the true midpoint) on the left.
        v_avg = 0.5 * (v0 + v1)
        sLa, cLa = math.sin(lat_avg), math.cos(lat_avg)
        w_in_mid = np.array(
            [
                Om * cLa + v_avg[1] / (R_N1 + h_avg),
                -v_avg[0] / (R_M1 + h_avg),
                -Om * sLa - v_avg[1] * sLa / cLa / (R_N1 + h_avg),
            ]
        )
        C1 = rotvec_to_dcm(-w_in_mid * dt) @ C @ rotvec_to_dcm(dth_c)
        self._count += 1
        if self._count % 256 == 0:
            C1 = orthonormalize(C1)

        self._prev_vel = v0
        s.time_s = imu.time_s
        s.lat_rad, s.lon_rad, s.alt_m = lat1, lon1, h1
        s.vel_n_mps = v1
        s.C_b_n = C1


def nav_rates(state: NavState, omega_ib_b_rps: np.ndarray, f_b_mps2: np.ndarray) -> dict[str, np.ndarray | float]:
    """Continuous-time navigation equations: time derivatives of (lat, lon, h, v_n) and the rates of C_b_n.

    Returns ``lat_dot, lon_dot, h_dot, vel_dot`` and ``omega_in_n`` so that
    dC_b_n/dt = C_b_n [ω_ib^b×] − [ω_in^n×] C_b_n. Used by tests and by the error-model derivation.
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
