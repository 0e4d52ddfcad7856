"""Strapdown mechanization in local-level NED on the WGS-84 Earth.

One step integrates an IMU interval (Δθ, Δv) with Earth rate, transport rate, Coriolis and normal gravity.
From true increments (an integrating IMU) the two-sample coning and sculling corrections are applied; from
rate samples (Δθ = ω·dt) only the velocity rotation term is.
"""

from __future__ import annotations

import math

import numpy as np

from . import earth, kernel
from .rotation import orthonormalize
from .types import ImuSample, NavState


class Strapdown:
    """Nominal-state integrator. Holds the previous increments needed by coning/sculling.

    The bias estimates in ``state`` are removed from every sample before integration.
    """

    __slots__ = ("_count", "_kernel", "_prev_dtheta", "_prev_dvel", "_prev_vel", "dt_s", "dtheta_c", "dvel_c", "state")

    def __init__(self, state: NavState, compiled: bool = True) -> None:
        """``compiled``: the numba kernel when :mod:`.kernel` has one (else, and with False, :func:`step_floats`)."""
        self.state = state
        self._kernel = STEP if compiled else step_floats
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
        """Advance the nominal state to ``imu.time_s`` (:func:`step_floats`, compiled when :mod:`.kernel` can)."""
        self.step_accumulate(imu, None)

    def step_accumulate(self, imu: ImuSample, acc: Acc | None) -> Acc | None:
        """:meth:`step`, and ``acc`` (Σ bias-corrected Δθ, Σ Δv and Σ dt since the last covariance step, 7 floats)
        plus this interval's, returned (None for None)."""
        s = self.state
        prev, pv = self._prev_dtheta, self._prev_vel
        vel = tuple(s.vel_n_mps.tolist())
        out = self._kernel(
            imu.dt_s, imu.from_rates, tuple(imu.dtheta_b_rad.tolist()), tuple(imu.dvel_b_mps.tolist()),
            tuple(s.bias_gyro_rps.tolist()), tuple(s.bias_accel_mps2.tolist()),
            prev is not None, prev if prev is not None else _ZERO3, self._prev_dvel,
            pv is not None, pv if pv is not None else _ZERO3,
            s.lat_rad, s.lon_rad, s.alt_m, vel, tuple(map(tuple, s.C_b_n.tolist())),
            acc if acc is not None else _ZERO7,
        )  # fmt: skip
        lat1, lon1, h1, vel1, C1_rows, dtheta_c, dvel_c, acc1 = out
        self.dt_s = imu.dt_s
        self.dtheta_c = self._prev_dtheta = dtheta_c
        self.dvel_c = self._prev_dvel = dvel_c
        C1 = np.array(C1_rows)
        self._count += 1
        if self._count % 256 == 0:
            C1 = orthonormalize(C1)
        self._prev_vel = vel
        s.time_s = imu.time_s
        s.lat_rad, s.lon_rad, s.alt_m = lat1, lon1, h1
        s.vel_n_mps = np.array(vel1)
        s.C_b_n = C1
        return acc1 if acc is not None else None


Vec3f = tuple[float, float, float]
Acc = tuple[float, float, float, float, float, float, float]
_ZERO3: Vec3f = (0.0, 0.0, 0.0)
_ZERO7: Acc = (0.0,) * 7


def step_floats(
    dt: float, from_rates: bool, dtheta: Vec3f, dvel: Vec3f, bias_gyro: Vec3f, bias_accel: Vec3f,
    has_prev: bool, prev_dtheta: Vec3f, prev_dvel: Vec3f, has_prev_vel: bool, prev_vel: Vec3f,
    lat: float, lon: float, h: float, vel: Vec3f, C_rows: tuple[Vec3f, Vec3f, Vec3f], acc: Acc,
):  # fmt: skip
    """One strapdown step on Python floats and tuples: the same source runs as Python and compiled by numba
    (:mod:`.kernel`), so the two give the same bits. Returns the new position, velocity and attitude rows, the
    bias-corrected increments, and ``acc`` plus them (Σ Δθ, Σ Δv, Σ dt of the covariance step).

    Floats, not numpy: on 3-vectors numpy's per-call overhead is most of the cost. The same step in vector form,
    with the equations it implements, is :func:`companion.nav.reference.strapdown_step_reference`
    (tests/test_fast_paths.py proves the two equal); the BCH composition of :func:`_rotate` is derived in
    docs/derivations.md."""
    t0, t1, t2 = dtheta
    a0, a1, a2 = dvel
    g0, g1, g2 = bias_gyro
    b0, b1, b2 = bias_accel
    t0, t1, t2 = t0 - g0 * dt, t1 - g1 * dt, t2 - g2 * dt
    a0, a1, a2 = a0 - b0 * dt, a1 - b1 * dt, a2 - b2 * dt

    # Body-frame corrections: rotation of Δv, and two-sample coning and sculling (Savage).
    v0_ = a0 + 0.5 * (t1 * a2 - t2 * a1)
    v1_ = a1 + 0.5 * (t2 * a0 - t0 * a2)
    v2_ = a2 + 0.5 * (t0 * a1 - t1 * a0)
    c0, c1, c2 = t0, t1, t2
    if not from_rates and has_prev:
        p0, p1, p2 = prev_dtheta
        q0, q1, q2 = prev_dvel
        c0 += (p1 * t2 - p2 * t1) / 12.0
        c1 += (p2 * t0 - p0 * t2) / 12.0
        c2 += (p0 * t1 - p1 * t0) / 12.0
        v0_ += ((p1 * a2 - p2 * a1) + (q1 * t2 - q2 * t1)) / 12.0
        v1_ += ((p2 * a0 - p0 * a2) + (q2 * t0 - q0 * t2)) / 12.0
        v2_ += ((p0 * a1 - p1 * a0) + (q0 * t1 - q1 * t0)) / 12.0

    vn, ve, vd = vel
    # Earth terms at the interval midpoint, velocity extrapolated from the previous interval.
    if not has_prev_vel:
        mn, me, md = vn, ve, vd
    else:
        pn, pe, pd = prev_vel
        mn, me, md = 1.5 * vn - 0.5 * pn, 1.5 * ve - 0.5 * pe, 1.5 * vd - 0.5 * pd
    h_mid = h - 0.5 * md * dt
    R_M, R_N = earth.radii(lat)
    sL, cL = math.sin(lat), math.cos(lat)
    Om = earth.OMEGA_IE_RPS
    rn, rm = R_N + h_mid, R_M + h_mid
    wie0, wie2 = Om * cL, -Om * sL
    wen0, wen1, wen2 = me / rn, -mn / rm, -me * sL / cL / rn
    w0, w1, w2 = (wie0 + wen0) * dt, wen1 * dt, (wie2 + wen2) * dt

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
    # C1 = exp([r×]) C exp([c×]), r = −ω_in(mid) dt, as one rotation on floats.
    C1 = _rotate(r0, r1, r2, C_rows, c0, c1, c2)
    acc1 = (acc[0] + t0, acc[1] + t1, acc[2] + t2, acc[3] + a0, acc[4] + a1, acc[5] + a2, acc[6] + dt)
    return lat1, lon1, h1, (n0, n1, n2), C1, (t0, t1, t2), (a0, a1, a2), acc1


def _exp_coeffs(a2: float) -> tuple[float, float]:
    """sin(a)/a and (1 − cos a)/a² of Rodrigues' formula for a² = |v|², by their series for tiny angles."""
    if a2 < 1e-12:
        return 1.0 - a2 / 6.0, 0.5 - a2 / 24.0
    a = math.sqrt(a2)
    return math.sin(a) / a, (1.0 - math.cos(a)) / a2


def _rotate(x: float, y: float, z: float, C, u: float, v: float, w: float) -> tuple[tuple[float, float, float], ...]:
    """exp([r×]) C exp([c×]) for r = (x, y, z), c = (u, v, w) and C given as rows of floats, as one rotation:
    exp([r×]) C = C exp([ρ×]) exactly with ρ = Cᵀr, and exp([ρ×]) exp([c×]) = exp([φ×]) with φ = ρ + c + ½ ρ×c
    + c×(c×ρ)/12 (BCH to third order in c; ρ, the Earth and transport rate over one sample, is ≈ 1e-6 rad). What
    is left out, |ρ|²|c|/12 and |c|⁴|ρ|/720, is of order 1e-15 rad per sample at 1 rad/s and 100 Hz."""
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = C
    p0 = b00 * x + b10 * y + b20 * z
    p1 = b01 * x + b11 * y + b21 * z
    p2 = b02 * x + b12 * y + b22 * z
    # c×(c×ρ) = c (c·ρ) − ρ |c|²; the other third-order term, ρ×(ρ×c), is |ρ|/|c| smaller
    k, q = (u * p0 + v * p1 + w * p2) / 12.0, (u * u + v * v + w * w) / 12.0
    x = u + p0 + 0.5 * (p1 * w - p2 * v) + (u * k - p0 * q)
    y = v + p1 + 0.5 * (p2 * u - p0 * w) + (v * k - p1 * q)
    z = w + p2 + 0.5 * (p0 * v - p1 * u) + (w * k - p2 * q)
    # C exp([φ×]), Rodrigues' formula (rotation.rotvec_to_dcm) on floats
    s, c = _exp_coeffs(x * x + y * y + z * z)
    cxy, cxz, cyz = c * x * y, c * x * z, c * y * z
    r00, r01, r02 = 1.0 - c * (y * y + z * z), cxy - s * z, cxz + s * y
    r10, r11, r12 = cxy + s * z, 1.0 - c * (x * x + z * z), cyz - s * x
    r20, r21, r22 = cxz - s * y, cyz + s * x, 1.0 - c * (x * x + y * y)
    return (
        (b00 * r00 + b01 * r10 + b02 * r20, b00 * r01 + b01 * r11 + b02 * r21, b00 * r02 + b01 * r12 + b02 * r22),
        (b10 * r00 + b11 * r10 + b12 * r20, b10 * r01 + b11 * r11 + b12 * r21, b10 * r02 + b11 * r12 + b12 * r22),
        (b20 * r00 + b21 * r10 + b22 * r20, b20 * r01 + b21 * r11 + b22 * r21, b20 * r02 + b21 * r12 + b22 * r22),
    )


#: the step every Strapdown uses by default: compiled by numba when it can be (kernel.STATUS says which)
STEP = kernel.compile_step(step_floats, _rotate, _exp_coeffs, earth)
