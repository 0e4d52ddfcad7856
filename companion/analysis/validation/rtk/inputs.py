"""The drive's inputs: the documented geometry, the seeded GPS degradation and outages, the RTK reference, the
IMU samples in the body frame, the filter settings."""

from __future__ import annotations

import contextlib
import ctypes
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion import SOURCE_ROOT
from companion.analysis.data import rtk_drive
from companion.nav import earth
from companion.nav.config import FilterConfig
from companion.nav.rotation import euler_to_dcm
from companion.nav.types import GpsFix, ImuSample

Array = NDArray[np.float64]

PROJECT_ROOT = SOURCE_ROOT
DATASET = "rtk_drive"  # found through companion.analysis.data.paths (COMPANION_DATA, ../shared/data, the fetch cache)
DEFAULT_CONFIG = PROJECT_ROOT / "config" / "rtk_drive.toml"
RTK_EPOCH_S = 0.25  # 4 Hz solution
RTK_VELOCITY_LAG_S = 0.125  # the .pos velocity is the mean over the preceding epoch interval
SETTLE_S = 30.0  # velocity and heading statistics start this long after the filters start
HEADING_MIN_SPEED_MPS = 5.0  # heading is compared with the RTK course over ground above this speed ...
HEADING_MAX_YAW_RATE_RPS = math.radians(3.0)  # ... and below this yaw rate (little sideslip)


# -- geometry, degradation, inputs ------------------------------------------------------------------------------
@dataclass(frozen=True)
class DriveGeometry:
    """IMU mounting, lever arms and IMU time offset of the drive (data README; the author's drive_config.py)."""

    imu_rpy_deg: tuple[float, float, float] = (180.0, 0.0, 180.0)  # IMU orientation
    imu_misalign_rpy_deg: tuple[float, float, float] = (0.0, -6.79, 5.35)  # further misalignment to the body
    imu_offset_v_m: tuple[float, float, float] = (0.0, 0.0, -0.65)  # from the vehicle origin, FRD
    antenna_offset_v_m: tuple[float, float, float] = (0.0, -0.05, -0.65)
    imu_time_offset_s: float = -0.125  # added to the IMU stamps (they lag)

    @property
    def C_imu_b(self) -> Array:
        """Sensor axes → body FRD (``v_b = C_imu_b @ v_imu``): the two Euler triples added, as the author does."""
        r, p, y = np.radians(np.add(self.imu_rpy_deg, self.imu_misalign_rpy_deg))
        return euler_to_dcm(float(r), float(p), float(y)).T

    @property
    def lever_arm_b_m(self) -> Array:
        """Antenna relative to the IMU (the navigation point), body FRD [m]."""
        return np.subtract(self.antenna_offset_v_m, self.imu_offset_v_m).astype(float)


@dataclass(frozen=True)
class GpsDegradation:
    """How the RTK fixes become a drone-class receiver's, and when it is switched off."""

    rate_hz: float = 1.0  # must divide the 4 Hz of the RTK solution
    sigma_pos_ne_m: float = 1.5  # per horizontal axis
    sigma_pos_d_m: float = 3.0
    sigma_vel_mps: float = 0.1  # per axis (GpsFix carries one velocity accuracy)
    first_outage_s: float = 90.0  # from the first RTK epoch; the car first moves at 39 s
    outage_period_s: float = 60.0
    outage_s: float = 15.0  # fixes in (start, start + outage_s] are withheld


@dataclass(frozen=True)
class Reference:
    """Fixed (Q = 1) RTK epochs, the withheld ones included: antenna position, velocity re-timed to the epoch."""

    t_s: Array
    lat_rad: Array
    lon_rad: Array
    alt_m: Array  # ellipsoidal height
    vel_n_mps: Array  # (N, 3) NED


@dataclass(frozen=True)
class Outage:
    start_s: float  # time of the last fix before the outage
    end_s: float  # start + outage_s: the last withheld fix, where the dead-reckoned error is measured


@dataclass(frozen=True)
class DriveInputs:
    """Everything both filters get, on one clock: seconds from the first RTK epoch (``t0_gpst_s``)."""

    t0_gpst_s: float
    imu_t_s: Array  # (N,) sample times, IMU time offset applied
    gyro_b_rps: Array  # (N, 3) body FRD rate samples
    accel_b_mps2: Array  # (N, 3) body FRD specific force samples
    fixes: list[GpsFix]  # degraded, outages removed
    reference: Reference
    outages: list[Outage]
    lever_arm_b_m: Array
    degradation: GpsDegradation
    seed: int


def retimed_rtk_velocity(pos: rtk_drive.PosLog) -> Array:
    """RTK velocity valid at each epoch: the mean of the value stamped there and the next (each is valid
    0.125 s before its stamp); the last epoch, or one followed by a gap, keeps its own value."""
    v = pos.vel_ned_mps
    out = v.copy()
    ok = np.abs(np.diff(pos.t_gpst_s) - RTK_EPOCH_S) < 1e-3
    out[:-1][ok] = 0.5 * (v[:-1][ok] + v[1:][ok])
    return out


def ned_from(lat: Array, lon: Array, h: Array, lat0: float, lon0: float, h0: float) -> Array:
    """NED offsets of geodetic points from a nearby origin [m] (local radii; mm-accurate over the drive's 1 km)."""
    R_M, R_N = earth.radii(lat0)
    return np.column_stack([(lat - lat0) * (R_M + h0), (lon - lon0) * (R_N + h0) * math.cos(lat0), -(h - h0)])


def rtk_velocity_lag_s(pos: rtk_drive.PosLog, lags_s: Array | None = None) -> float:
    """How long before its stamp the reported horizontal RTK velocity is valid, by comparing it with the
    differences of the RTK positions (whose midpoints are exact): the lag of smallest RMS difference."""
    lags = np.arange(0.0, 0.2501, 0.0125) if lags_s is None else lags_s
    t = pos.t_gpst_s - pos.t_gpst_s[0]
    ned = ned_from(pos.lat_rad, pos.lon_rad, pos.h_m, pos.lat_rad[0], pos.lon_rad[0], pos.h_m[0])
    v_pos = np.diff(ned, axis=0) / np.diff(t)[:, None]
    t_mid = 0.5 * (t[1:] + t[:-1])
    moving = np.hypot(v_pos[:, 0], v_pos[:, 1]) > 1.0
    rms = []
    for lag in lags:
        v = np.column_stack([np.interp(t_mid, t - lag, pos.vel_ned_mps[:, i]) for i in range(2)])
        rms.append(float(np.sqrt(np.mean((v - v_pos[:, :2])[moving] ** 2))))
    return float(lags[int(np.argmin(rms))])


def build_inputs(
    imu: rtk_drive.ImuLog,
    pos: rtk_drive.PosLog,
    geometry: DriveGeometry | None = None,
    degradation: GpsDegradation | None = None,
    seed: int = 0,
    duration_s: float | None = None,
) -> DriveInputs:
    """The adapter: mounting, time offset, decimation, seeded noise and outages (all unit and frame work here).

    The noise of every 1 Hz epoch of the whole drive is drawn first, so a shortened run (``duration_s``) sees the
    same noise as the first part of the full one."""
    geometry = geometry or DriveGeometry()
    deg = degradation or GpsDegradation()
    t0 = float(pos.t_gpst_s[0])
    t_pos = pos.t_gpst_s - t0
    t_end = float(t_pos[-1]) if duration_s is None else min(float(duration_s), float(t_pos[-1]))

    C = geometry.C_imu_b
    t_imu = imu.t_gpst_s + geometry.imu_time_offset_s - t0
    keep = (t_imu >= 0.0) & (t_imu <= t_end)
    gyro_b = imu.gyro_rps[keep] @ C.T
    accel_b = imu.accel_mps2[keep] @ C.T

    vel = retimed_rtk_velocity(pos)
    step = round(1.0 / (deg.rate_hz * RTK_EPOCH_S))
    if abs(step * RTK_EPOCH_S * deg.rate_hz - 1.0) > 1e-9:
        raise ValueError(f"GPS rate {deg.rate_hz} Hz does not divide the 4 Hz RTK solution")
    idx = np.flatnonzero(np.round(t_pos / RTK_EPOCH_S).astype(np.int64) % step == 0)
    rng = np.random.default_rng(seed)
    noise_pos = rng.normal(size=(len(idx), 3)) * np.array([deg.sigma_pos_ne_m, deg.sigma_pos_ne_m, deg.sigma_pos_d_m])
    noise_vel = rng.normal(size=(len(idx), 3)) * deg.sigma_vel_mps

    outages = []
    a = deg.first_outage_s
    while a + deg.outage_s <= t_end:
        outages.append(Outage(a, a + deg.outage_s))
        a += deg.outage_period_s

    fixes: list[GpsFix] = []
    for j, i in enumerate(idx):
        t = float(t_pos[i])
        if t > t_end + 1e-9:
            break
        if any(o.start_s + 1e-6 < t <= o.end_s + 1e-6 for o in outages):
            continue
        lat, lon, alt = earth.displace(float(pos.lat_rad[i]), float(pos.lon_rad[i]), float(pos.h_m[i]), noise_pos[j])
        fixes.append(
            GpsFix(t, lat, lon, alt, vel[i] + noise_vel[j], 3, deg.sigma_pos_ne_m, deg.sigma_pos_d_m, deg.sigma_vel_mps)
        )

    q1 = (pos.q == 1) & (t_pos <= t_end)
    ref = Reference(t_pos[q1], pos.lat_rad[q1], pos.lon_rad[q1], pos.h_m[q1], vel[q1])
    return DriveInputs(t0, t_imu[keep], gyro_b, accel_b, fixes, ref, outages, geometry.lever_arm_b_m, deg, seed)


def imu_samples(inp: DriveInputs) -> list[ImuSample]:
    """Our IMU records: the trapezoidal mean of consecutive rate samples over each interval (as pyins does)."""
    t = inp.imu_t_s
    dt = np.diff(t)
    dth = 0.5 * (inp.gyro_b_rps[1:] + inp.gyro_b_rps[:-1]) * dt[:, None]
    dv = 0.5 * (inp.accel_b_mps2[1:] + inp.accel_b_mps2[:-1]) * dt[:, None]
    return [ImuSample(float(t[k + 1]), float(dt[k]), dth[k], dv[k], True) for k in range(len(dt))]


def load_filter_config(path: Path | None = DEFAULT_CONFIG, lever_arm_b_m: Array | None = None) -> FilterConfig:
    """The filter settings for this drive: ``[filter]`` of a TOML file read by the service's configuration loader
    (defaults of the drone service otherwise), vision off, the antenna lever arm from the geometry."""
    from companion.onboard.config import load_config

    cfg = load_config(path).filter
    cfg.vision.enabled = False
    cfg.init.wait_for_course = True  # a car: its course is its heading, and both filters start from it
    lever = DriveGeometry().lever_arm_b_m if lever_arm_b_m is None else lever_arm_b_m
    cfg.gps.lever_arm_b_m = (float(lever[0]), float(lever[1]), float(lever[2]))
    return cfg


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[int]:
    """Limit the OpenBLAS libraries loaded in this process (numpy's and scipy's) to one thread, then restore them.

    Both filters work on 15×15 to 30×30 matrices, where BLAS threads only add contention: on a 2-core machine
    shared with other work, a 30×30 ``scipy.linalg.expm`` (pyins' covariance step) was measured at 5–7 ms with two
    threads and 0.1–0.4 ms with one.
    What threadpoolctl does, without the dependency: the documented ``*_set_num_threads`` entry points
    of the libraries found in ``/proc/self/maps`` (Linux; elsewhere nothing is changed). Yields how many
    libraries were limited."""
    names = [
        ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
        ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
        ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
        ("openblas_get_num_threads", "openblas_set_num_threads"),
    ]
    import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS, used by pyins' expm)

    restore: list[tuple[Any, int]] = []
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.lower() and ".so" in line}
    except OSError:
        paths = set()
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, put in names:
            if hasattr(lib, get) and hasattr(lib, put):
                restore.append((getattr(lib, put), int(getattr(lib, get)())))
                getattr(lib, put)(ctypes.c_int(1))
                break
    try:
        yield len(restore)
    finally:
        for put, n in restore:
            put(ctypes.c_int(n))
