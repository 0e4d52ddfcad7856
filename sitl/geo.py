"""Vectorised copies of the few :mod:`companion.nav.earth` / ``rotation`` formulas the simulator needs.

The nav versions take scalars (they sit on the filter's per-sample path); the simulator evaluates thousands of
epochs at once. Tests check that both agree.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.nav.earth import A_M, E2, GAMMA_E_MPS2, K_SOMIGLIANA, M_GEODETIC, OMEGA_IE_RPS, F

Arr = NDArray[np.float64]


def radii(lat: ArrayLike) -> tuple[Arr, Arr]:
    """(R_M, R_N) [m] for an array of latitudes [rad]."""
    w2 = 1.0 - E2 * np.sin(lat) ** 2
    return A_M * (1.0 - E2) / (w2 * np.sqrt(w2)), A_M / np.sqrt(w2)


def gravity(lat: ArrayLike, alt: ArrayLike) -> Arr:
    """Normal gravity [m/s²], as :func:`companion.nav.earth.gravity`."""
    s2 = np.sin(lat) ** 2
    alt = np.asarray(alt)
    g0 = GAMMA_E_MPS2 * (1.0 + K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A_M * (1.0 + F + M_GEODETIC - 2.0 * F * s2) * alt + 3.0 * alt**2 / A_M**2)


def earth_rate_n(lat: ArrayLike) -> Arr:
    """ω_ie^n, shape (N, 3)."""
    lat = np.asarray(lat)
    return OMEGA_IE_RPS * np.stack([np.cos(lat), np.zeros_like(lat), -np.sin(lat)], axis=-1)


def transport_rate_n(lat: ArrayLike, alt: ArrayLike, vel_n: Arr) -> Arr:
    """ω_en^n, shape (N, 3)."""
    R_M, R_N = radii(lat)
    rn = R_N + alt
    vn, ve = vel_n[..., 0], vel_n[..., 1]
    return np.stack([ve / rn, -vn / (R_M + alt), -ve * np.tan(lat) / rn], axis=-1)


def euler_to_dcm(euler: Arr) -> Arr:
    """C_b_n = Rz(yaw) Ry(pitch) Rx(roll) for (N, 3) Euler angles, shape (N, 3, 3)."""
    cr, cp, cy = np.cos(euler).T
    sr, sp, sy = np.sin(euler).T
    return np.stack(
        [
            np.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy], -1),
            np.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy], -1),
            np.stack([-sp, sr * cp, cr * cp], -1),
        ],
        axis=-2,
    )


def C_n_e(lat: ArrayLike, lon: ArrayLike) -> Arr:
    """NED → ECEF DCMs, shape (N, 3, 3)."""
    sL, cL, sl, cl = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    z = np.zeros_like(sL)
    return np.stack(
        [np.stack([-sL * cl, -sl, -cL * cl], -1), np.stack([-sL * sl, cl, -cL * sl], -1), np.stack([cL, z, -sL], -1)],
        axis=-2,
    )


def geodetic_to_ecef(lat: ArrayLike, lon: ArrayLike, alt: ArrayLike) -> Arr:
    """WGS-84 geodetic → ECEF [m], shape (N, 3)."""
    _, R_N = radii(lat)
    r = (R_N + alt) * np.cos(lat)
    return np.stack([r * np.cos(lon), r * np.sin(lon), (R_N * (1.0 - E2) + alt) * np.sin(lat)], axis=-1)


def displace(lat: Arr, lon: Arr, alt: Arr, dr_n: Arr) -> tuple[Arr, Arr, Arr]:
    """Vectorised :func:`companion.nav.earth.displace` (first order in the NED displacement)."""
    R_M, R_N = radii(lat)
    return lat + dr_n[..., 0] / (R_M + alt), lon + dr_n[..., 1] / ((R_N + alt) * np.cos(lat)), alt - dr_n[..., 2]
