"""Strapdown mechanization in local-level NED on the WGS-84 Earth.

One step integrates an IMU interval (Δθ, Δv) with Earth rate, transport rate, Coriolis and normal gravity.
From true increments (an integrating IMU) the two-sample coning and sculling corrections are applied; from
rate samples (Δθ = ω·dt) only the velocity rotation term is.
"""

from __future__ import annotations

import math

import numpy as np

from . import earth
from .rotation import orthonormalize
from .types import ImuSample, NavState


class Strapdown:
    """Nominal-state integrator. Holds the previous increments needed by coning/sculling.

    The bias estimates in ``state`` are removed from every sample before integration.
    """

    __slots__ = ("_count", "_prev_dtheta", "_prev_dvel", "_prev_vel", "dt_s", "dtheta_c", "dvel_c", "state")

    def __init__(self, state: NavState) -> None:
        self.state = state
        self._prev_dtheta: tuple[float, float, float] | None = None
        self._prev_dvel: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._prev_vel: tuple[float, float, float] | None = None
        self._count = 0
        self.dt_s = 1.0  #: last interval [s]
        #: last bias-corrected increments Δθ [rad] and Δv [m/s] (floats: the filter accumulates them per sample)
        self.dtheta_c: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.dvel_c: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def omega_ib_b_rps(self) -> np.ndarray:
        """Last bias-corrected angular rate."""
        dt = self.dt_s
        return np.array([self.dtheta_c[0] / dt, self.dtheta_c[1] / dt, self.dtheta_c[2] / dt])

    @property
    def f_b_mps2(self) -> np.ndarray:
        """Last bias-corrected specific force."""
        dt = self.dt_s
        return np.array([self.dvel_c[0] / dt, self.dvel_c[1] / dt, self.dvel_c[2] / dt])

    def reset_history(self) -> None:
        """Forget the previous interval (after a gap or a state jump)."""
        self._prev_dtheta = None
        self._prev_vel = None

    def step(self, imu: ImuSample) -> None:
        """Advance the nominal state to ``imu.time_s``.

        Written on Python floats: on 3-vectors numpy's per-call overhead is most of the cost.
        """
        s = self.state
        dt = imu.dt_s
        bg, ba = s.bias_gyro_rps, s.bias_accel_mps2
        t0, t1, t2 = imu.dtheta_b_rad.tolist()
        a0, a1, a2 = imu.dvel_b_mps.tolist()
        g0, g1, g2 = bg.tolist()
        b0, b1, b2 = ba.tolist()
        t0, t1, t2 = t0 - g0 * dt, t1 - g1 * dt, t2 - g2 * dt
        a0, a1, a2 = a0 - b0 * dt, a1 - b1 * dt, a2 - b2 * dt
        self.dt_s = dt
        self.dtheta_c = (t0, t1, t2)
        self.dvel_c = (a0, a1, a2)

        # Body-frame corrections: rotation of Δv, and two-sample coning and sculling (Savage).
        v0_ = a0 + 0.5 * (t1 * a2 - t2 * a1)
        v1_ = a1 + 0.5 * (t2 * a0 - t0 * a2)
        v2_ = a2 + 0.5 * (t0 * a1 - t1 * a0)
        c0, c1, c2 = t0, t1, t2
        prev = self._prev_dtheta
        if not imu.from_rates and prev is not None:
            p0, p1, p2 = prev
            q0, q1, q2 = self._prev_dvel
            c0 += (p1 * t2 - p2 * t1) / 12.0
            c1 += (p2 * t0 - p0 * t2) / 12.0
            c2 += (p0 * t1 - p1 * t0) / 12.0
            v0_ += ((p1 * a2 - p2 * a1) + (q1 * t2 - q2 * t1)) / 12.0
            v1_ += ((p2 * a0 - p0 * a2) + (q2 * t0 - q0 * t2)) / 12.0
            v2_ += ((p0 * a1 - p1 * a0) + (q0 * t1 - q1 * t0)) / 12.0
        self._prev_dtheta = (t0, t1, t2)
        self._prev_dvel = (a0, a1, a2)

        lat, lon, h = s.lat_rad, s.lon_rad, s.alt_m
        vn, ve, vd = s.vel_n_mps.tolist()
        # Earth terms at the interval midpoint, velocity extrapolated from the previous interval.
        if self._prev_vel is None:
            mn, me, md = vn, ve, vd
        else:
            pn, pe, pd = self._prev_vel
            mn, me, md = 1.5 * vn - 0.5 * pn, 1.5 * ve - 0.5 * pe, 1.5 * vd - 0.5 * pd
        h_mid = h - 0.5 * md * dt
        R_M, R_N = earth.radii(lat)
        sL, cL = math.sin(lat), math.cos(lat)
        Om = earth.OMEGA_IE_RPS
        rn, rm = R_N + h_mid, R_M + h_mid
        wie0, wie2 = Om * cL, -Om * sL
        wen0, wen1, wen2 = me / rn, -mn / rm, -me * sL / cL / rn
        w0, w1, w2 = (wie0 + wen0) * dt, wen1 * dt, (wie2 + wen2) * dt

        C = s.C_b_n
        C_rows = C.tolist()
        (C00, C01, C02), (C10, C11, C12), (C20, C21, C22) = C_rows
        f0 = C00 * v0_ + C01 * v1_ + C02 * v2_
        f1 = C10 * v0_ + C11 * v1_ + C12 * v2_
        f2 = C20 * v0_ + C21 * v1_ + C22 * v2_
        # Δv_sf^n = (I − ½[ω_in dt×]) C Δv_b
        d0 = f0 - 0.5 * (w1 * f2 - w2 * f1)
        d1 = f1 - 0.5 * (w2 * f0 - w0 * f2)
        d2 = f2 - 0.5 * (w0 * f1 - w1 * f0)
        g = earth.gravity(lat, h_mid)
        k0, k1, k2 = 2.0 * wie0 + wen0, wen1, 2.0 * wie2 + wen2  # 2ω_ie + ω_en
        n0 = vn + d0 - (k1 * md - k2 * me) * dt
        n1 = ve + d1 - (k2 * mn - k0 * md) * dt
        n2 = vd + d2 + (g - (k0 * me - k1 * mn)) * dt

        # Position: trapezoidal velocity, height first, then latitude, then longitude (Groves §5.4).
        h1 = h - 0.5 * (vd + n2) * dt
        h_avg = 0.5 * (h + h1)
        lat1 = lat + 0.5 * (vn + n0) * dt / (R_M + h_avg)
        lat_avg = 0.5 * (lat + lat1)
        R_M1, R_N1 = earth.radii(lat_avg)
        cLa, sLa = math.cos(lat_avg), math.sin(lat_avg)
        lon1 = lon + 0.5 * (ve + n1) * dt / ((R_N1 + h_avg) * cLa)

        # Attitude: body rotation on the right, navigation-frame rotation (at the true midpoint) on the left.
        va_n, va_e = 0.5 * (vn + n0), 0.5 * (ve + n1)
        rn1 = R_N1 + h_avg
        r0 = -(Om * cLa + va_e / rn1) * dt
        r1 = va_n / (R_M1 + h_avg) * dt
        r2 = (Om * sLa + va_e * sLa / cLa / rn1) * dt
        # C1 = exp([r×]) C exp([c×]), r = −ω_in(mid) dt: two 3×3 products in floats.
        C1 = np.array(_rotate(r0, r1, r2, C_rows, c0, c1, c2))
        self._count += 1
        if self._count % 256 == 0:
            C1 = orthonormalize(C1)

        self._prev_vel = (vn, ve, vd)
        s.time_s = imu.time_s
        s.lat_rad, s.lon_rad, s.alt_m = lat1, lon1, h1
        s.vel_n_mps = np.array([n0, n1, n2])
        s.C_b_n = C1


def _exp_coeffs(a2: float) -> tuple[float, float]:
    """sin(a)/a and (1 − cos a)/a² of Rodrigues' formula for a² = |v|², by their series for tiny angles."""
    if a2 < 1e-12:
        return 1.0 - a2 / 6.0, 0.5 - a2 / 24.0
    a = math.sqrt(a2)
    return math.sin(a) / a, (1.0 - math.cos(a)) / a2


def _rotate(x: float, y: float, z: float, C, u: float, v: float, w: float) -> tuple[tuple[float, float, float], ...]:
    """exp([(x, y, z)×]) C exp([(u, v, w)×]) for C given as rows of floats (:func:`rotation.rotvec_to_dcm` on
    both sides, without numpy: one frame and no intermediate matrices on the per-sample path)."""
    s, c = _exp_coeffs(x * x + y * y + z * z)
    cxy, cxz, cyz = c * x * y, c * x * z, c * y * z
    l00, l01, l02 = 1.0 - c * (y * y + z * z), cxy - s * z, cxz + s * y
    l10, l11, l12 = cxy + s * z, 1.0 - c * (x * x + z * z), cyz - s * x
    l20, l21, l22 = cxz - s * y, cyz + s * x, 1.0 - c * (x * x + y * y)
    s, c = _exp_coeffs(u * u + v * v + w * w)
    cxy, cxz, cyz = c * u * v, c * u * w, c * v * w
    r00, r01, r02 = 1.0 - c * (v * v + w * w), cxy - s * w, cxz + s * v
    r10, r11, r12 = cxy + s * w, 1.0 - c * (u * u + w * w), cyz - s * u
    r20, r21, r22 = cxz - s * v, cyz + s * u, 1.0 - c * (u * u + v * v)
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = C
    # M = L C, then M R, each entry summed in the same order as a row-times-column product
    m00 = l00 * b00 + l01 * b10 + l02 * b20
    m01 = l00 * b01 + l01 * b11 + l02 * b21
    m02 = l00 * b02 + l01 * b12 + l02 * b22
    m10 = l10 * b00 + l11 * b10 + l12 * b20
    m11 = l10 * b01 + l11 * b11 + l12 * b21
    m12 = l10 * b02 + l11 * b12 + l12 * b22
    m20 = l20 * b00 + l21 * b10 + l22 * b20
    m21 = l20 * b01 + l21 * b11 + l22 * b21
    m22 = l20 * b02 + l21 * b12 + l22 * b22
    return (
        (m00 * r00 + m01 * r10 + m02 * r20, m00 * r01 + m01 * r11 + m02 * r21, m00 * r02 + m01 * r12 + m02 * r22),
        (m10 * r00 + m11 * r10 + m12 * r20, m10 * r01 + m11 * r11 + m12 * r21, m10 * r02 + m11 * r12 + m12 * r22),
        (m20 * r00 + m21 * r10 + m22 * r20, m20 * r01 + m21 * r11 + m22 * r21, m20 * r02 + m21 * r12 + m22 * r22),
    )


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
