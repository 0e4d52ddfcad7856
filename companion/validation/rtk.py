"""GPS/INS on a real car drive (the ``rtk_drive`` dataset): our Navigator and pyins on the same inputs.

The drive (549 s, MEMS IMU at 100 Hz, RTK GNSS at 4 Hz, described in ``companion.data.fetch``) is turned into
the inputs of a drone-class GPS/INS and both filters are run on them in the same process:

* **IMU**: rotated from the sensor axes into the vehicle body frame (FRD) with the documented mounting, its time
  stamps moved by the documented offset, and put on the clock of the RTK solution (GPST, seconds from its first
  epoch). Both filters get the same rate samples; ours as trapezoidal increments over each sample interval, pyins
  computes the same from the rate samples itself (``compute_increments_from_imu(..., "rate")``).
* **GPS**: the 4 Hz RTK fixes decimated to 1 Hz and degraded with seeded white noise (σ 1.5 m north and east, 3 m
  down, 0.1 m/s per velocity axis; ``numpy.random.Generator``, no global state); simulated 15 s outages every
  60 s withhold the fixes. The receiver reports these σ as its accuracy; both filters fuse position and velocity at
  the antenna with the same lever arm.
* **Reference**: every fixed (Q = 1) RTK epoch, including the withheld ones.

Conventions (the data README and the data author's ``drive_config.py``/``GNSS_IMU.py`` in rtklibexplorer/GNSS_IMU):

* Mounting: the author adds the two roll/pitch/yaw triples, (180, 0, 180) + (0, −6.79, 5.35) = (180, −6.79,
  185.35) deg, and forms Groves' coordinate transformation matrix from them, ``f_b = C f_imu`` with
  ``C = euler_to_dcm(180°, −6.79°, 185.35°).T`` in our ZYX convention. This is what levels the parked car (pitch
  0.0°, roll −1.1° on the first 34 s); composing the two rotations instead leaves a 13° pitch.
* Lever arms: offsets from the vehicle origin in the body frame (forward, right, down): IMU (0, 0, −0.65) m, antenna
  (0, −0.05, −0.65) m, so the antenna sits at (0, −0.05, 0) m from the IMU, our navigation point. (The author's
  code uses imu − antenna; with 5 cm either sign is far below what 1.5 m fixes can resolve.)
* IMU time: the stamps lag by 0.125 s, so ``t_true = stamp + imu_time_offset_s`` with ``imu_time_offset_s =
  −0.125`` (the author's ``imu_t_off``). Checked: fed RTK-grade fixes (4 Hz, 2 cm) our filter's residuals are
  smallest at −0.125 s of the offsets −0.25 … +0.125 s in steps of 1/16 s (2.0 cm against 2.2–2.8 cm).
* RTK velocity: the ``.pos`` file's velocity is north, east, **up** (the loader returns NED). It is the mean over
  the preceding 0.25 s epoch interval, i.e. valid 0.125 s *before* its stamp (checked against the position
  differences: :func:`rtk_velocity_lag_s`); it is re-timed to the epoch as the mean of two consecutive values
  before it is degraded or compared.

Outputs: ``metrics.json``, PNG plots and a side-by-side table (:func:`main`, ``companion validate rtk``).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import json
import math
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.data import paths, rtk_drive
from companion.nav import earth
from companion.nav.config import FilterConfig
from companion.nav.metrics import anees_bounds, angle_diff, max_abs, rms
from companion.nav.rotation import dcm_to_euler, euler_to_dcm
from companion.nav.types import GpsFix, ImuSample, NavState
from companion.outdir import make_out_dir

Array = NDArray[np.float64]

PROJECT_ROOT = Path(__file__).resolve().parents[2]
DATASET = "rtk_drive"  # found through companion.data.paths (COMPANION_DATA, ../shared/data, the fetch cache)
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


def _ned_from(lat: Array, lon: Array, h: Array, lat0: float, lon0: float, h0: float) -> Array:
    """NED offsets of geodetic points from a nearby origin [m] (local radii; mm-accurate over the drive's 1 km)."""
    R_M, R_N = earth.radii(lat0)
    return np.column_stack([(lat - lat0) * (R_M + h0), (lon - lon0) * (R_N + h0) * math.cos(lat0), -(h - h0)])


def rtk_velocity_lag_s(pos: rtk_drive.PosLog, lags_s: Array | None = None) -> float:
    """How long before its stamp the reported horizontal RTK velocity is valid, by comparing it with the
    differences of the RTK positions (whose midpoints are exact): the lag of smallest RMS difference."""
    lags = np.arange(0.0, 0.2501, 0.0125) if lags_s is None else lags_s
    t = pos.t_gpst_s - pos.t_gpst_s[0]
    ned = _ned_from(pos.lat_rad, pos.lon_rad, pos.h_m, pos.lat_rad[0], pos.lon_rad[0], pos.h_m[0])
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
    from companion.config import load_config

    cfg = load_config(path).filter
    cfg.vision.enabled = False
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


# -- the two filters ----------------------------------------------------------------------------------------
@dataclass
class Track:
    """A filter's solution at the IMU rate (navigation point = IMU) and its 1σ at a lower rate."""

    name: str
    t_s: Array
    lat_rad: Array
    lon_rad: Array
    alt_m: Array
    vel_n_mps: Array  # (N, 3)
    C_b_n: Array  # (N, 3, 3)
    sd_t_s: Array
    sd_pos_n_m: Array  # (M, 3)
    sd_vel_n_mps: Array  # (M, 3)
    sd_yaw_rad: Array  # (M,)
    run_time_s: float
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class InitialState:
    """Where both filters start: our Navigator's initialization (first fix faster than 3 m/s)."""

    nav: NavState
    sd_pos_ne_m: float
    sd_pos_d_m: float
    sd_vel_mps: float
    sd_roll_pitch_rad: float
    sd_yaw_rad: float


def run_ours(inp: DriveInputs, cfg: FilterConfig, sd_every: int = 10) -> tuple[Track, InitialState]:
    """Our Navigator on the inputs: fixes handed over as the IMU passes their time (late by < 10 ms, which the
    navigator extrapolates). The wall time covers the navigator loop and the recording, not the input adapter;
    ``info["cpu_time_s"]`` is the CPU time of this process over the same loop."""
    from companion.nav import state as st
    from companion.nav.navigator import Navigator

    samples = imu_samples(inp)
    n = len(samples)
    t = np.full(n, np.nan)
    lat, lon, alt = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    vel, C = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    m = n // sd_every + 2
    sd_t, sd_yaw = np.full(m, np.nan), np.full(m, np.nan)
    sd_pos, sd_vel = np.full((m, 3), np.nan), np.full((m, 3), np.nan)
    nav = Navigator(cfg)
    fixes = inp.fixes
    j, k, ks = 0, 0, 0
    init: InitialState | None = None
    t_start, c_start = time.perf_counter(), time.process_time()
    for s in samples:
        while j < len(fixes) and fixes[j].time_s <= s.time_s:
            nav.gps(fixes[j])
            j += 1
        nav.imu(s)
        f = nav.filter
        if f is None:
            continue
        x = f.nav
        if init is None:
            P = f.P
            init = InitialState(
                x.copy(), math.sqrt(P[0, 0]), math.sqrt(P[2, 2]), math.sqrt(P[3, 3]),
                math.sqrt(P[6, 6]), math.sqrt(P[8, 8]),
            )  # fmt: skip
        t[k], lat[k], lon[k], alt[k] = x.time_s, x.lat_rad, x.lon_rad, x.alt_m
        vel[k] = x.vel_n_mps
        C[k] = x.C_b_n
        if k % sd_every == 0:
            e = nav.estimate()
            if e is not None:
                sd_t[ks], sd_pos[ks], sd_vel[ks], sd_yaw[ks] = e.time_s, e.sd_pos_n_m, e.sd_vel_n_mps, e.sd_euler_rad[2]
                ks += 1
        k += 1
    run_time, cpu_time = time.perf_counter() - t_start, time.process_time() - c_start
    if init is None:
        raise RuntimeError("our filter never initialized (no fix faster than filter.init.min_speed_mps)")
    counters = {key: v for key, v in sorted(nav.counters.items()) if not key.startswith("imu.received")}
    track = Track(
        "ours", t[:k], lat[:k], lon[:k], alt[:k], vel[:k], C[:k],
        sd_t[:ks], sd_pos[:ks], sd_vel[:ks], sd_yaw[:ks], run_time,
        {"counters": counters, "reset_counter": nav.reset_counter, "imu_samples": n, "n_error_states": st.N_CORE,
         "cpu_time_s": cpu_time},
    )  # fmt: skip
    return track, init


def pyins_sensor_models(cfg: FilterConfig):
    """pyins' gyro and accelerometer models with our filter's noise densities, bias walks and bias priors."""
    from pyins import inertial_sensor

    n = cfg.imu
    gyro = inertial_sensor.EstimationModel(
        bias_sd=cfg.init.gyro_bias_rps, noise=n.gyro_noise_rps_per_sqrt_hz, bias_walk=n.gyro_bias_rw_rps_per_sqrt_s
    )
    accel = inertial_sensor.EstimationModel(
        bias_sd=cfg.init.accel_bias_mps2,
        noise=n.accel_noise_mps2_per_sqrt_hz,
        bias_walk=n.accel_bias_rw_mps2_per_sqrt_s,
    )
    return gyro, accel


def run_pyins(inp: DriveInputs, cfg: FilterConfig, init: InitialState, time_step_s: float = 0.1) -> Track:
    """pyins' feedback (EKF) filter on the same inputs: its strapdown from the same body-frame rate samples, its
    Kalman filter with GNSS position and NED velocity at the same antenna lever arm, from the same initial state.

    Equivalent settings: the IMU noise densities and bias random walks of ``cfg.imu``, the initial bias σ of
    ``cfg.init``, the fixes' σ (1.5 m north/east, 3 m down set on ``Position.R``, whose constructor takes one σ),
    and the initial σ of our initialization (pyins takes one position σ for all axes: the north/east one).
    pyins has no innovation gate. ``time_step_s`` is its covariance step (its default, 0.1 s; ours is 0.05 s).
    The wall time covers ``run_feedback_filter`` only, as does ``info["cpu_time_s"]`` (CPU time of this process)."""
    import pandas as pd
    from pyins import filters, measurements, strapdown, transform, util

    imu_df = pd.DataFrame(
        np.hstack([inp.gyro_b_rps, inp.accel_b_mps2]), index=inp.imu_t_s, columns=util.GYRO_COLS + util.ACCEL_COLS
    )
    x0 = init.nav
    t_init = x0.time_s
    increments = strapdown.compute_increments_from_imu(imu_df, "rate")
    increments = increments[increments.index > t_init + 1e-9]
    roll, pitch, yaw = dcm_to_euler(x0.C_b_n)
    pva = pd.Series(
        [math.degrees(x0.lat_rad), math.degrees(x0.lon_rad), x0.alt_m, *x0.vel_n_mps,
         math.degrees(roll), math.degrees(pitch), math.degrees(yaw)],
        index=util.TRAJECTORY_COLS, name=t_init,
    )  # fmt: skip
    gyro_model, accel_model = pyins_sensor_models(cfg)
    fixes = [f for f in inp.fixes if f.time_s > t_init]
    ft = np.array([f.time_s for f in fixes])
    pos_df = pd.DataFrame(
        {"lat": [math.degrees(f.lat_rad) for f in fixes], "lon": [math.degrees(f.lon_rad) for f in fixes],
         "alt": [f.alt_m for f in fixes]},
        index=ft,
    )  # fmt: skip
    vel_df = pd.DataFrame(np.array([f.vel_n_mps for f in fixes]), index=ft, columns=util.VEL_COLS)
    deg = inp.degradation
    lever = np.asarray(inp.lever_arm_b_m, float)
    pos_meas = measurements.Position(pos_df, deg.sigma_pos_ne_m, imu_to_antenna_b=lever)
    pos_meas.R = np.diag([deg.sigma_pos_ne_m**2, deg.sigma_pos_ne_m**2, deg.sigma_pos_d_m**2])
    vel_meas = measurements.NedVelocity(vel_df, deg.sigma_vel_mps, imu_to_antenna_b=lever)
    t_start, c_start = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():  # pyins 1.0.1 on pandas 3: "The copy keyword is deprecated" (its own call)
        warnings.filterwarnings("ignore", message="The copy keyword is deprecated")
        res = filters.run_feedback_filter(
            pva,
            init.sd_pos_ne_m,
            init.sd_vel_mps,
            math.degrees(init.sd_roll_pitch_rad),
            math.degrees(init.sd_yaw_rad),
            increments,
            gyro_model,
            accel_model,
            measurements=[pos_meas, vel_meas],
            time_step=time_step_s,
        )
    run_time, cpu_time = time.perf_counter() - t_start, time.process_time() - c_start
    tr = res.trajectory
    sd = res.trajectory_sd
    rph = tr[util.RPH_COLS].to_numpy()
    return Track(
        "pyins",
        tr.index.to_numpy(float),
        np.radians(tr["lat"].to_numpy()),
        np.radians(tr["lon"].to_numpy()),
        tr["alt"].to_numpy(float),
        tr[util.VEL_COLS].to_numpy(float),
        transform.mat_from_rph(rph),
        sd.index.to_numpy(float),
        sd[util.NED_COLS].to_numpy(float),
        sd[util.VEL_COLS].to_numpy(float),
        np.radians(sd["heading"].to_numpy(float)),
        run_time,
        {"time_step_s": time_step_s, "increments": len(increments), "fixes": len(fixes), "cpu_time_s": cpu_time},
    )


# -- evaluation ---------------------------------------------------------------------------------------------
@dataclass
class Errors:
    """A track against the reference at every reference epoch it covers (antenna point)."""

    t_s: Array
    pos_n_m: Array  # (N, 3) estimate − RTK
    vel_n_mps: Array
    sd_pos_n_m: Array
    sd_vel_n_mps: Array
    yaw_rad: Array
    sd_yaw_rad: Array
    cog_rad: Array  # RTK course over ground
    speed_mps: Array  # RTK horizontal speed
    yaw_rate_rps: Array  # from the gyros


def _interp_rows(t: Array, tp: Array, fp: Array) -> Array:
    flat = fp.reshape(len(tp), -1)
    out = np.column_stack([np.interp(t, tp, flat[:, i]) for i in range(flat.shape[1])])
    return out.reshape((len(t), *fp.shape[1:]))


def _sd_at(t: Array, sd_t: Array, sd: Array) -> Array:
    i = np.clip(np.searchsorted(sd_t, t, side="right") - 1, 0, len(sd_t) - 1)
    return sd[i]


def track_errors(track: Track, inp: DriveInputs) -> Errors:
    """Antenna position and velocity of the track (IMU point + C l, v + C(ω×l)) minus RTK, at reference epochs."""
    ref = inp.reference
    m = (ref.t_s >= track.t_s[0]) & (ref.t_s <= track.t_s[-1])
    t = ref.t_s[m]
    lat = np.interp(t, track.t_s, track.lat_rad)
    lon = np.interp(t, track.t_s, track.lon_rad)
    alt = np.interp(t, track.t_s, track.alt_m)
    vel = _interp_rows(t, track.t_s, track.vel_n_mps)
    C = _interp_rows(t, track.t_s, track.C_b_n)
    lever = np.asarray(inp.lever_arm_b_m, float)
    w_b = _interp_rows(t, inp.imu_t_s, inp.gyro_b_rps)
    lat_r, lon_r, h_r = ref.lat_rad[m], ref.lon_rad[m], ref.alt_m[m]
    R_M, R_N = earth.radii(float(np.mean(lat_r)))
    e_pos = np.column_stack(
        [(lat - lat_r) * (R_M + h_r), (lon - lon_r) * (R_N + h_r) * np.cos(lat_r), -(alt - h_r)]
    ) + np.einsum("nij,j->ni", C, lever)
    e_vel = vel + np.einsum("nij,nj->ni", C, np.cross(w_b, lever)) - ref.vel_n_mps[m]
    v_r = ref.vel_n_mps[m]
    yaw_rate = np.einsum("nj,nj->n", C[:, 2, :], w_b)  # body rate resolved on the local vertical
    return Errors(
        t, e_pos, e_vel,
        _sd_at(t, track.sd_t_s, track.sd_pos_n_m), _sd_at(t, track.sd_t_s, track.sd_vel_n_mps),
        np.arctan2(C[:, 1, 0], C[:, 0, 0]), _sd_at(t, track.sd_t_s, track.sd_yaw_rad),
        np.arctan2(v_r[:, 1], v_r[:, 0]), np.hypot(v_r[:, 0], v_r[:, 1]), yaw_rate,
    )  # fmt: skip


def evaluate(track: Track, inp: DriveInputs, t_start_s: float) -> dict[str, Any]:
    """The figures of one filter: outage-end position errors, velocity and heading statistics, NEES.

    NEES uses the diagonal σ (pyins reports no cross-covariances); the 95% bounds assume independent samples,
    which successive 4 Hz epochs are not, so for velocity and heading they are indicative only."""
    e = track_errors(track, inp)
    ends = []
    for o in inp.outages:
        i = int(np.searchsorted(e.t_s, o.end_s + 1e-6, side="right") - 1)
        if i < 0 or e.t_s[i] <= o.start_s:
            continue
        p, s = e.pos_n_m[i], e.sd_pos_n_m[i]
        ends.append(
            {
                "t_s": float(e.t_s[i]),
                "dead_reckoning_s": float(e.t_s[i] - o.start_s),
                "horizontal_err_m": float(math.hypot(p[0], p[1])),
                "vertical_err_m": float(abs(p[2])),
                "pos_err_n_m": p.round(3).tolist(),
                "sd_pos_n_m": s.round(3).tolist(),
                "nees_pos": float(np.sum((p / s) ** 2)),
                "heading_sd_deg": float(np.degrees(e.sd_yaw_rad[i])),
            }
        )
    h = np.array([x["horizontal_err_m"] for x in ends])
    v = np.array([x["vertical_err_m"] for x in ends])
    nees_pos = np.array([x["nees_pos"] for x in ends])

    w = e.t_s >= t_start_s
    ev, sv = e.vel_n_mps[w], e.sd_vel_n_mps[w]
    nees_vel = np.sum((ev / sv) ** 2, axis=1)
    in_outage = np.zeros(len(e.t_s), bool)
    for o in inp.outages:
        in_outage |= (e.t_s > o.start_s) & (e.t_s <= o.end_s)
    aided = w & ~in_outage

    hd = w & (e.speed_mps > HEADING_MIN_SPEED_MPS) & (np.abs(e.yaw_rate_rps) < HEADING_MAX_YAW_RATE_RPS)
    dpsi = angle_diff(e.yaw_rad[hd], e.cog_rad[hd])
    sd_psi = e.sd_yaw_rad[hd]
    return {
        "outage_end": {
            "count": len(ends),
            "horizontal_rms_m": rms(h),
            "horizontal_max_m": max_abs(h),
            "vertical_rms_m": rms(v),
            "vertical_max_m": max_abs(v),
            "anees_pos": float(np.mean(nees_pos)) if len(ends) else float("nan"),
            "anees_pos_95pct_bounds": anees_bounds(len(ends), 3),
            "per_outage": ends,
        },
        "aided": {
            "horizontal_pos_rms_m": rms(np.hypot(e.pos_n_m[aided, 0], e.pos_n_m[aided, 1])),
            "vertical_pos_rms_m": rms(e.pos_n_m[aided, 2]),
        },
        "velocity": {
            "epochs": int(w.sum()),
            "horizontal_rms_mps": rms(np.hypot(ev[:, 0], ev[:, 1])),
            "vertical_rms_mps": rms(ev[:, 2]),
            "rms_vel_n_mps": [rms(ev[:, i]) for i in range(3)],
            "horizontal_rms_in_outages_mps": rms(np.hypot(*e.vel_n_mps[w & in_outage, :2].T)),
            "horizontal_rms_with_gps_mps": rms(np.hypot(*e.vel_n_mps[aided, :2].T)),
            "anees_vel": float(np.mean(nees_vel)) if len(nees_vel) else float("nan"),
            "anees_vel_95pct_bounds_if_independent": anees_bounds(len(nees_vel), 3),
        },
        "heading": {
            "epochs": int(hd.sum()),
            "criteria": f"speed > {HEADING_MIN_SPEED_MPS} m/s, "
            f"|yaw rate| < {math.degrees(HEADING_MAX_YAW_RATE_RPS):.0f} deg/s",
            "minus_cog_mean_deg": float(np.degrees(np.mean(dpsi))) if len(dpsi) else float("nan"),
            "minus_cog_rms_deg": float(np.degrees(rms(dpsi))),
            "minus_cog_max_deg": float(np.degrees(max_abs(dpsi))),
            "sd_median_deg": float(np.degrees(np.median(sd_psi))) if len(sd_psi) else float("nan"),
            "nees_vs_cog": float(np.mean((dpsi / sd_psi) ** 2)) if len(dpsi) else float("nan"),
            "within_2sd_fraction": float(np.mean(np.abs(dpsi) < 2.0 * sd_psi)) if len(dpsi) else float("nan"),
        },
        "run_time_s": track.run_time_s,
        "info": track.info,
    }


def data_checks(imu: rtk_drive.ImuLog, pos: rtk_drive.PosLog, geometry: DriveGeometry) -> dict[str, float]:
    """What the data say about the documented conventions (independent of either filter)."""
    t = imu.t_gpst_s - imu.t_gpst_s[0]
    parked = t < 34.0
    f_b = geometry.C_imu_b @ imu.accel_mps2[parked].mean(axis=0)
    w_b = geometry.C_imu_b @ imu.gyro_rps[parked].mean(axis=0)
    ned = _ned_from(pos.lat_rad, pos.lon_rad, pos.h_m, pos.lat_rad[0], pos.lon_rad[0], pos.h_m[0])
    tp = pos.t_gpst_s
    up_from_pos = -np.diff(ned[:, 2]) / np.diff(tp)
    up_reported = -0.5 * (pos.vel_ned_mps[1:, 2] + pos.vel_ned_mps[:-1, 2])  # both valid mid-interval ... roughly
    return {
        "parked_roll_deg": math.degrees(math.atan2(-f_b[1], -f_b[2])),
        "parked_pitch_deg": math.degrees(math.atan2(f_b[0], math.hypot(f_b[1], f_b[2]))),
        "parked_specific_force_mps2": float(np.linalg.norm(f_b)),
        "parked_gyro_b_dps": np.degrees(w_b).round(4).tolist(),
        "rtk_velocity_valid_before_stamp_s": rtk_velocity_lag_s(pos),
        "rtk_vertical_velocity_corr_with_dh_dt": float(np.corrcoef(up_from_pos, up_reported)[0, 1]),
    }


# -- plots, table, command ----------------------------------------------------------------------------------
def _shade_outages(ax: Any, inp: DriveInputs) -> None:
    for k, o in enumerate(inp.outages):
        ax.axvspan(o.start_s, o.end_s, color="0.85", lw=0, label="GPS outage" if k == 0 else None)


def write_plots(out: Path, inp: DriveInputs, tracks: list[Track], errors: list[Errors]) -> list[Path]:
    """map.png, position_error.png, velocity_error.png, heading.png, outage_errors.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"ours": "tab:blue", "pyins": "tab:orange"}
    paths = []
    ref = inp.reference
    lat0, lon0, h0 = float(ref.lat_rad[0]), float(ref.lon_rad[0]), float(ref.alt_m[0])
    ref_ned = _ned_from(ref.lat_rad, ref.lon_rad, ref.alt_m, lat0, lon0, h0)

    fig, ax = plt.subplots(figsize=(8, 8))
    ax.plot(ref_ned[:, 1], ref_ned[:, 0], color="k", lw=0.8, label="RTK (reference)")
    for tr in tracks:
        ned = _ned_from(tr.lat_rad, tr.lon_rad, tr.alt_m, lat0, lon0, h0)
        for k, o in enumerate(inp.outages):
            s = (tr.t_s > o.start_s) & (tr.t_s <= o.end_s)
            mine = tr.name == "ours"
            ax.plot(ned[s, 1], ned[s, 0], color=colours.get(tr.name), lw=1.5, ls="-" if mine else "--",
                    zorder=3 if mine else 2, label=f"{tr.name}, dead reckoning" if k == 0 else None)  # fmt: skip
    fx = np.array([[f.lat_rad, f.lon_rad, f.alt_m] for f in inp.fixes])
    fned = _ned_from(fx[:, 0], fx[:, 1], fx[:, 2], lat0, lon0, h0)
    ax.plot(fned[:, 1], fned[:, 0], ".", ms=2, color="0.5", label="degraded 1 Hz fixes")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("car drive: RTK path and the 15 s GPS outages")
    paths.append(out / "map.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    for tr, e in zip(tracks, errors, strict=True):
        c = colours.get(tr.name)
        axes[0].plot(e.t_s, np.hypot(e.pos_n_m[:, 0], e.pos_n_m[:, 1]), color=c, lw=0.8, label=tr.name)
        axes[0].plot(e.t_s, 3 * np.hypot(e.sd_pos_n_m[:, 0], e.sd_pos_n_m[:, 1]), color=c, lw=0.6, ls="--",
                     label=f"{tr.name} 3σ")  # fmt: skip
        axes[1].plot(e.t_s, e.pos_n_m[:, 2], color=c, lw=0.8, label=tr.name)
        axes[1].plot(e.t_s, 3 * e.sd_pos_n_m[:, 2], color=c, lw=0.6, ls="--")
        axes[1].plot(e.t_s, -3 * e.sd_pos_n_m[:, 2], color=c, lw=0.6, ls="--")
    for ax in axes:
        _shade_outages(ax, inp)
    axes[0].set_ylabel("horizontal error [m]")
    axes[1].set_ylabel("down error [m]")
    axes[1].set_xlabel("time from the first RTK epoch [s]")
    axes[0].set_ylim(0, None)
    axes[0].legend(loc="upper left", fontsize=8, ncol=3)
    axes[0].set_title("antenna position minus RTK (degraded 1 Hz GPS, 15 s outages)")
    paths.append(out / "position_error.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    for tr, e in zip(tracks, errors, strict=True):
        for i, ax in enumerate(axes):
            ax.plot(e.t_s, e.vel_n_mps[:, i], color=colours.get(tr.name), lw=0.7, label=tr.name)
    for i, ax in enumerate(axes):
        _shade_outages(ax, inp)
        ax.set_ylabel(["north", "east", "down"][i] + " [m/s]")
    axes[0].legend(loc="upper left", fontsize=8)
    axes[0].set_title("velocity minus RTK velocity")
    axes[2].set_xlabel("time from the first RTK epoch [s]")
    paths.append(out / "velocity_error.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    for tr, e in zip(tracks, errors, strict=True):
        c = colours.get(tr.name)
        ok = (e.speed_mps > HEADING_MIN_SPEED_MPS) & (np.abs(e.yaw_rate_rps) < HEADING_MAX_YAW_RATE_RPS)
        d = np.degrees(angle_diff(e.yaw_rad, e.cog_rad))
        axes[0].plot(e.t_s[ok], d[ok], ".", ms=2, color=c, label=f"{tr.name}: heading − course over ground")
        axes[0].plot(e.t_s, 3 * np.degrees(e.sd_yaw_rad), color=c, lw=0.7, ls="--", label=f"{tr.name} ±3σ heading")
        axes[0].plot(e.t_s, -3 * np.degrees(e.sd_yaw_rad), color=c, lw=0.7, ls="--")
        axes[1].semilogy(e.t_s, np.degrees(e.sd_yaw_rad), color=c, lw=0.8, label=tr.name)
    for ax in axes:
        _shade_outages(ax, inp)
    axes[0].set_ylabel("[deg]")
    axes[0].set_ylim(-10, 10)
    axes[0].legend(loc="upper left", fontsize=8, ncol=2)
    axes[0].set_title(
        f"heading consistency (points: speed > {HEADING_MIN_SPEED_MPS:.0f} m/s, "
        f"|yaw rate| < {math.degrees(HEADING_MAX_YAW_RATE_RPS):.0f} deg/s)"
    )
    axes[1].set_ylabel("heading σ [deg]")
    axes[1].set_xlabel("time from the first RTK epoch [s]")
    axes[1].legend(loc="upper right", fontsize=8)
    paths.append(out / "heading.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    width = 0.8 / max(len(tracks), 1)
    for k, (tr, e) in enumerate(zip(tracks, errors, strict=True)):
        vals_h, vals_v = [], []
        for o in inp.outages:
            i = int(np.searchsorted(e.t_s, o.end_s + 1e-6, side="right") - 1)
            ok = i >= 0 and e.t_s[i] > o.start_s
            vals_h.append(math.hypot(*e.pos_n_m[i, :2]) if ok else np.nan)
            vals_v.append(abs(e.pos_n_m[i, 2]) if ok else np.nan)
        x = np.arange(len(inp.outages)) + (k - (len(tracks) - 1) / 2) * width
        axes[0].bar(x, vals_h, width, color=colours.get(tr.name), label=tr.name)
        axes[1].bar(x, vals_v, width, color=colours.get(tr.name), label=tr.name)
    labels = [f"{o.start_s:.0f} s" for o in inp.outages]
    for ax, what in zip(axes, ("horizontal", "vertical"), strict=True):
        ax.set_xticks(np.arange(len(labels)), labels, fontsize=8)
        ax.set_ylabel(f"{what} error at the outage end [m]")
        ax.set_xlabel("outage start")
        ax.legend(fontsize=8)
    paths.append(out / "outage_errors.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    return paths


TABLE_ROWS = [
    ("outage-end horizontal RMS [m]", ("outage_end", "horizontal_rms_m"), "{:.2f}"),
    ("outage-end horizontal max [m]", ("outage_end", "horizontal_max_m"), "{:.2f}"),
    ("outage-end vertical RMS [m]", ("outage_end", "vertical_rms_m"), "{:.2f}"),
    ("outage-end vertical max [m]", ("outage_end", "vertical_max_m"), "{:.2f}"),
    ("outage-end position ANEES (3 dof)", ("outage_end", "anees_pos"), "{:.2f}"),
    ("position RMS with GPS, horiz. [m]", ("aided", "horizontal_pos_rms_m"), "{:.2f}"),
    ("velocity RMS horizontal [m/s]", ("velocity", "horizontal_rms_mps"), "{:.3f}"),
    ("velocity RMS vertical [m/s]", ("velocity", "vertical_rms_mps"), "{:.3f}"),
    ("velocity RMS with GPS, horiz. [m/s]", ("velocity", "horizontal_rms_with_gps_mps"), "{:.3f}"),
    ("velocity ANEES (3 dof)", ("velocity", "anees_vel"), "{:.2f}"),
    ("heading − COG mean [deg]", ("heading", "minus_cog_mean_deg"), "{:+.2f}"),
    ("heading − COG RMS [deg]", ("heading", "minus_cog_rms_deg"), "{:.2f}"),
    ("heading σ median [deg]", ("heading", "sd_median_deg"), "{:.2f}"),
    ("heading NEES vs COG", ("heading", "nees_vs_cog"), "{:.2f}"),
    ("filter run time [s]", ("run_time_s",), "{:.2f}"),
]


def format_table(results: dict[str, dict[str, Any]]) -> str:
    """A compact side-by-side table of the filters' figures (one column per filter)."""
    names = list(results)
    lines = [f"{'':36s}" + "".join(f"{n:>10s}" for n in names)]
    for label, keys, fmt in TABLE_ROWS:
        cells = []
        for n in names:
            v: Any = results[n]
            for key in keys:
                v = v[key]
            cells.append(f"{fmt.format(v):>10s}")
        lines.append(f"{label:36s}" + "".join(cells))
    if "ours" in results and "pyins" in results:
        r = results["pyins"]["run_time_s"] / results["ours"]["run_time_s"]
        lines.append(f"{'run time ratio pyins / ours':36s}{r:>10.2f}")
    return "\n".join(lines)


@dataclass
class ValidationResult:
    metrics: dict[str, Any]
    inputs: DriveInputs
    tracks: list[Track]
    errors: list[Errors]


def validate(
    data_dir: Path | None = None,
    seed: int = 0,
    duration_s: float | None = None,
    peer: bool = True,
    config_path: Path | None = DEFAULT_CONFIG,
    geometry: DriveGeometry | None = None,
    degradation: GpsDegradation | None = None,
    pos_log: rtk_drive.PosLog | None = None,
    imu_log: rtk_drive.ImuLog | None = None,
) -> ValidationResult:
    """Load (or take) the logs, build the inputs, run ours and (``peer``) pyins, evaluate both."""
    geometry = geometry or DriveGeometry()
    data_dir = Path(data_dir) if data_dir is not None else paths.dataset_dir(DATASET)
    imu = imu_log if imu_log is not None else rtk_drive.load_imu(Path(data_dir) / "imu_1934.csv")
    pos = pos_log if pos_log is not None else rtk_drive.load_pos(Path(data_dir) / "gnss_1934_sf.pos")
    inp = build_inputs(imu, pos, geometry, degradation, seed, duration_s)
    cfg = load_filter_config(config_path, geometry.lever_arm_b_m)
    with single_threaded_blas() as n_blas:
        ours, init = run_ours(inp, cfg)
        tracks = [ours]
        if peer:
            tracks.append(run_pyins(inp, cfg, init))
    t_start = init.nav.time_s + SETTLE_S
    results = {tr.name: evaluate(tr, inp, t_start) for tr in tracks}
    errors = [track_errors(tr, inp) for tr in tracks]
    deg = inp.degradation
    metrics: dict[str, Any] = {
        "dataset": "rtklibexplorer/GNSS_IMU drive_0708",
        "seed": seed,
        "duration_s": float(inp.imu_t_s[-1]),
        "t0_gpst_s": inp.t0_gpst_s,
        "filters_start_s": init.nav.time_s,
        "statistics_from_s": t_start,
        "geometry": {
            **{k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(geometry).items()},
            "C_imu_b": geometry.C_imu_b.round(6).tolist(),
            "lever_arm_b_m": geometry.lever_arm_b_m.tolist(),
        },
        "gps_degradation": dataclasses.asdict(deg),
        "outages": [[o.start_s, o.end_s] for o in inp.outages],
        "fixes": len(inp.fixes),
        "reference_epochs": len(inp.reference.t_s),
        "filter_config": str(config_path) if config_path else "service defaults",
        "filter_imu_noise": dataclasses.asdict(cfg.imu),
        "filter_init_sigma": dataclasses.asdict(cfg.init),
        "blas_libraries_limited_to_one_thread": n_blas,
        "data_checks": data_checks(imu, pos, geometry),
        "results": results,
    }
    if peer:
        metrics["run_time_ratio_pyins_over_ours"] = results["pyins"]["run_time_s"] / results["ours"]["run_time_s"]
    return ValidationResult(metrics, inp, tracks, errors)


class _Parser(argparse.ArgumentParser):
    """argparse that fails with one clear line and exit status 2 (as ``companion``'s own)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="companion validate rtk",
        description="GPS/INS on the rtklibexplorer car drive: our filter and pyins on the same degraded GPS "
        "(1 Hz, σ 1.5 m, 15 s outages every 60 s), scored against the withheld RTK fixes.",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory (metrics.json and PNG plots)")
    p.add_argument("--seed", type=int, default=0, help="seed of the GPS degradation (default 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="use the first S seconds of the drive")
    p.add_argument("--no-peer", action="store_true", help="run our filter only (pyins not needed)")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help=f"filter settings (default {DEFAULT_CONFIG})")
    p.add_argument("--data", type=Path, default=None, help="the recording (default: `companion data where`)")
    return p


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def main(argv: list[str] | None = None) -> int:
    """``companion validate rtk``: run, write ``metrics.json`` and the plots into ``--out``, print the table."""
    args = _parser().parse_args(argv)
    prog = "companion validate rtk"
    if args.duration is not None and not args.duration > 0:
        print(f"{prog}: error: --duration must be positive", file=sys.stderr)
        return 2
    try:
        args.data = paths.given_or_found(args.data, DATASET, "imu_1934.csv")
    except paths.DataNotFoundError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    for name in ("imu_1934.csv", "imu_1934.csv.tag", "gnss_1934_sf.pos"):
        if not (args.data / name).is_file():
            print(f"{prog}: error: {args.data / name} not found (run `make data`)", file=sys.stderr)
            return 2
    if args.config is not None and not args.config.is_file():
        print(f"{prog}: error: config file not found: {args.config}", file=sys.stderr)
        return 2
    if not args.no_peer:
        try:
            import pyins  # noqa: F401
        except ImportError:
            print(f"{prog}: error: pyins is not installed (pip install python-ins), or use --no-peer", file=sys.stderr)
            return 2
    if not make_out_dir(args.out, prog):
        return 2
    from companion.config import ConfigError

    try:
        res = validate(args.data, args.seed, args.duration, not args.no_peer, args.config)
    except ConfigError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    (args.out / "metrics.json").write_text(json.dumps(res.metrics, indent=2, default=_json_default) + "\n")
    plots = write_plots(args.out, res.inputs, res.tracks, res.errors)
    m = res.metrics
    print(
        f"car drive {m['duration_s']:.0f} s, seed {m['seed']}: {m['fixes']} fixes at 1 Hz, {len(m['outages'])} "
        f"outages of {res.inputs.degradation.outage_s:.0f} s, filters from {m['filters_start_s']:.1f} s"
    )
    print(format_table(m["results"]))
    print(f"wrote {args.out / 'metrics.json'}, " + ", ".join(str(p) for p in plots))
    return 0


if __name__ == "__main__":
    sys.exit(main())
