"""WGS-84 Earth model: radii of curvature, normal gravity, Earth and transport rate, frame conversions.

Geodetic ⇄ ECEF ⇄ local NED go through pymap3d; the few closed forms used on every IMU sample (radii,
gravity, rates) are written out here so the hot path does not pay pymap3d's argument handling.
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d
from numpy.typing import NDArray

_ELL = pymap3d.Ellipsoid.from_name("wgs84")

A_M: float = float(_ELL.semimajor_axis)  #: semi-major axis [m]
B_M: float = float(_ELL.semiminor_axis)  #: semi-minor axis [m]
F: float = float(_ELL.flattening)
E2: float = F * (2.0 - F)  #: first eccentricity squared
OMEGA_IE_RPS: float = 7.292115e-5  #: Earth rotation rate [rad/s] (WGS-84)
GM_M3PS2: float = 3.986004418e14  #: Earth's gravitational constant [m³/s²]
GAMMA_E_MPS2: float = 9.7803253359  #: normal gravity at the equator [m/s²]
GAMMA_P_MPS2: float = 9.8321849378  #: normal gravity at the poles [m/s²]
#: standard gravity [m/s²]: the unit "g" of data sheets and of mG (sensor units), not the local gravity above
G0_MPS2: float = 9.80665
K_SOMIGLIANA: float = (B_M * GAMMA_P_MPS2 - A_M * GAMMA_E_MPS2) / (A_M * GAMMA_E_MPS2)  #: Somigliana k
M_GEODETIC: float = OMEGA_IE_RPS**2 * A_M**2 * B_M / GM_M3PS2  #: m = ω²a²b/GM of the height correction

Vec3 = NDArray[np.float64]


def radii(lat_rad: float) -> tuple[float, float]:
    """Meridian (R_M, north–south) and transverse (R_N, east–west) radii of curvature [m]."""
    s2 = math.sin(lat_rad) ** 2
    w2 = 1.0 - E2 * s2
    w = math.sqrt(w2)
    return A_M * (1.0 - E2) / (w2 * w), A_M / w


def radii_dlat(lat_rad: float) -> tuple[float, float]:
    """d R_M / d lat and d R_N / d lat [m/rad], for the error-state Jacobians."""
    s, c = math.sin(lat_rad), math.cos(lat_rad)
    w2 = 1.0 - E2 * s * s
    R_M, R_N = radii(lat_rad)
    return 3.0 * R_M * E2 * s * c / w2, R_N * E2 * s * c / w2


def gravity(lat_rad: float, alt_m: float) -> float:
    """Normal gravity magnitude [m/s²] (Somigliana with the second-order height correction), down in n."""
    s2 = math.sin(lat_rad) ** 2
    g0 = GAMMA_E_MPS2 * (1.0 + K_SOMIGLIANA * s2) / math.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A_M * (1.0 + F + M_GEODETIC - 2.0 * F * s2) * alt_m + 3.0 * alt_m**2 / A_M**2)


def gravity_partials(lat_rad: float, alt_m: float) -> tuple[float, float]:
    """(∂g/∂lat [m/s²/rad], ∂g/∂h [1/s²]) of :func:`gravity`."""
    s, c = math.sin(lat_rad), math.cos(lat_rad)
    s2 = s * s
    w2 = 1.0 - E2 * s2
    num = 1.0 + K_SOMIGLIANA * s2
    g0 = GAMMA_E_MPS2 * num / math.sqrt(w2)
    dg0 = GAMMA_E_MPS2 * (2.0 * K_SOMIGLIANA * s * c / math.sqrt(w2) + num * E2 * s * c / w2**1.5)
    k = 1.0 + F + M_GEODETIC - 2.0 * F * s2
    hc = 1.0 - 2.0 / A_M * k * alt_m + 3.0 * alt_m**2 / A_M**2
    dhc_dlat = 2.0 / A_M * 4.0 * F * s * c * alt_m
    dg_dlat = dg0 * hc + g0 * dhc_dlat
    dg_dh = g0 * (-2.0 / A_M * k + 6.0 * alt_m / A_M**2)
    return dg_dlat, dg_dh


def earth_rate_n(lat_rad: float) -> Vec3:
    """ω_ie^n [rad/s]: Earth rotation seen in NED."""
    return np.array([OMEGA_IE_RPS * math.cos(lat_rad), 0.0, -OMEGA_IE_RPS * math.sin(lat_rad)])


def transport_rate_n(lat_rad: float, alt_m: float, vel_n_mps: Vec3) -> Vec3:
    """ω_en^n [rad/s]: rotation of NED relative to the Earth caused by moving over it."""
    R_M, R_N = radii(lat_rad)
    vn, ve = float(vel_n_mps[0]), float(vel_n_mps[1])
    rn = R_N + alt_m
    return np.array([ve / rn, -vn / (R_M + alt_m), -ve * math.tan(lat_rad) / rn])


def C_n_e(lat_rad: float, lon_rad: float) -> NDArray[np.float64]:
    """DCM mapping NED vectors into ECEF (the paper's eq. 8); C_e_n is its transpose (docs/design.md §3.1)."""
    sL, cL = math.sin(lat_rad), math.cos(lat_rad)
    sl, cl = math.sin(lon_rad), math.cos(lon_rad)
    return np.array(
        [
            [-sL * cl, -sl, -cL * cl],
            [-sL * sl, cl, -cL * sl],
            [cL, 0.0, -sL],
        ]
    )


def geodetic_to_ecef(lat_rad: float, lon_rad: float, alt_m: float) -> Vec3:
    """Geodetic (WGS-84 ellipsoidal height) → ECEF [m]."""
    x, y, z = pymap3d.geodetic2ecef(lat_rad, lon_rad, alt_m, ell=_ELL, deg=False)
    return np.array([x, y, z], dtype=float)


def ecef_to_geodetic(r_e_m: Vec3) -> tuple[float, float, float]:
    """ECEF [m] → (lat_rad, lon_rad, alt_m)."""
    lat, lon, alt = pymap3d.ecef2geodetic(float(r_e_m[0]), float(r_e_m[1]), float(r_e_m[2]), ell=_ELL, deg=False)
    return float(lat), float(lon), float(alt)


def geodetic_to_ned(
    lat_rad: float, lon_rad: float, alt_m: float, lat0_rad: float, lon0_rad: float, alt0_m: float
) -> Vec3:
    """Position [m] in the NED frame fixed at the origin (lat0, lon0, alt0)."""
    n, e, d = pymap3d.geodetic2ned(lat_rad, lon_rad, alt_m, lat0_rad, lon0_rad, alt0_m, ell=_ELL, deg=False)
    return np.array([n, e, d], dtype=float)


def ned_to_geodetic(r_n_m: Vec3, lat0_rad: float, lon0_rad: float, alt0_m: float) -> tuple[float, float, float]:
    """Inverse of :func:`geodetic_to_ned`."""
    lat, lon, alt = pymap3d.ned2geodetic(
        float(r_n_m[0]), float(r_n_m[1]), float(r_n_m[2]), lat0_rad, lon0_rad, alt0_m, ell=_ELL, deg=False
    )
    return float(lat), float(lon), float(alt)


def ned_offset(
    lat_rad: float, lon_rad: float, alt_m: float, lat_ref_rad: float, lon_ref_rad: float, alt_ref_m: float
) -> Vec3:
    """First-order NED displacement [m] of a point from a nearby reference (curvilinear metric).

    This is the metric of the filter's position error (``dr_n``). Exact to first order in the separation; use
    :func:`geodetic_to_ned` for separations beyond a few kilometres.
    """
    R_M, R_N = radii(lat_ref_rad)
    dlon = (lon_rad - lon_ref_rad + math.pi) % (2.0 * math.pi) - math.pi
    return np.array(
        [
            (lat_rad - lat_ref_rad) * (R_M + alt_ref_m),
            dlon * (R_N + alt_ref_m) * math.cos(lat_ref_rad),
            -(alt_m - alt_ref_m),
        ]
    )


def displace(lat_rad: float, lon_rad: float, alt_m: float, dr_n_m: Vec3) -> tuple[float, float, float]:
    """Move a geodetic point by a small NED displacement [m] (first-order inverse of :func:`ned_offset`)."""
    R_M, R_N = radii(lat_rad)
    return (
        lat_rad + float(dr_n_m[0]) / (R_M + alt_m),
        lon_rad + float(dr_n_m[1]) / ((R_N + alt_m) * math.cos(lat_rad)),
        alt_m - float(dr_n_m[2]),
    )
