"""The peer: pyins on the same IMU and GPS."""

from __future__ import annotations

import math
import time

import numpy as np

from companion.nav import earth
from companion.nav.config import FilterConfig
from companion.nav.rotation import dcm_to_euler, wrap_pi
from companion.nav.types import GpsFix

from .data import GPS_SIGMA_POS_M, GPS_SIGMA_VEL_MPS, Sequence
from .run import RunResult, initial_state


def run_pyins(
    seq: Sequence, cfg: FilterConfig, gps: list[GpsFix], t_end_s: float, yaw_error_rad: float, velocity: bool
) -> RunResult:
    """pyins' feedback EKF on the same IMU (body axes), the same GPS and the same initial state and σ."""
    import pandas as pd
    from pyins import filters, measurements, strapdown

    t_start = time.perf_counter()
    n = int(np.searchsorted(seq.imu_t_s, t_end_s + 1e-9, side="right"))
    imu = pd.DataFrame(
        np.hstack([seq.gyro_b_rps[:n], seq.accel_b_mps2[:n]]),
        index=seq.imu_t_s[:n],
        columns=["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"],
    )
    increments = strapdown.compute_increments_from_imu(imu, "rate")
    init, _ = initial_state(seq, cfg, gps[0], yaw_error_rad)
    roll, pitch, yaw = dcm_to_euler(init.C_b_n)
    pva = pd.Series(
        {
            "lat": math.degrees(init.lat_rad),
            "lon": math.degrees(init.lon_rad),
            "alt": init.alt_m,
            "VN": 0.0,
            "VE": 0.0,
            "VD": 0.0,
            "roll": math.degrees(roll),
            "pitch": math.degrees(pitch),
            "heading": math.degrees(yaw) % 360.0,
        },
        name=0.0,
    )
    from companion.analysis.validation.rtk import pyins_sensor_models

    gyro_model, accel_model = pyins_sensor_models(cfg)
    fixes = [f for f in gps[1:] if f.time_s <= t_end_s + 1e-9]
    t_fix = np.array([f.time_s for f in fixes])
    pos = pd.DataFrame(
        {
            "lat": [math.degrees(f.lat_rad) for f in fixes],
            "lon": [math.degrees(f.lon_rad) for f in fixes],
            "alt": [f.alt_m for f in fixes],
        },
        index=t_fix,
    )
    meas = [measurements.Position(pos, GPS_SIGMA_POS_M)]
    if velocity:
        vel = pd.DataFrame(np.array([f.vel_n_mps for f in fixes]), index=t_fix, columns=["VN", "VE", "VD"])
        meas.append(measurements.NedVelocity(vel, GPS_SIGMA_VEL_MPS))
    res = filters.run_feedback_filter(
        pva,
        GPS_SIGMA_POS_M,
        cfg.init.vel_mps,
        math.degrees(cfg.init.roll_pitch_rad),
        math.degrees(cfg.init.yaw_rad),
        increments,
        gyro_model,
        accel_model,
        measurements=meas,
        time_step=0.1,  # pyins' default covariance step
    )
    runtime = time.perf_counter() - t_start
    traj, traj_sd = res.trajectory, res.trajectory_sd
    sel = np.flatnonzero(seq.t_s <= min(t_end_s, float(traj.index[-1])) + 1e-9)
    ti = np.asarray(traj.index, float)
    k = np.clip(np.searchsorted(ti, seq.t_s[sel] - 1e-6), 0, len(ti) - 1)
    tr = traj.iloc[k]
    tsd = np.asarray(traj_sd.index, float)
    ksd = np.clip(np.searchsorted(tsd, seq.t_s[sel] + 1e-6, side="right") - 1, 0, len(tsd) - 1)
    sd = traj_sd.iloc[ksd]
    eul_est = np.radians(tr[["roll", "pitch", "heading"]].to_numpy())
    eul_err = np.degrees(wrap_pi(eul_est - seq.euler_rad[sel]))
    pos_err = []
    for (lat, lon, alt), j in zip(tr[["lat", "lon", "alt"]].to_numpy(), sel, strict=True):
        pos_err.append(
            earth.ned_offset(math.radians(lat), math.radians(lon), alt, seq.lat_rad[j], seq.lon_rad[j], seq.alt_m[j])
        )
    vel_err = tr[["VN", "VE", "VD"]].to_numpy() - seq.vel_n_mps[sel]
    err = np.column_stack([eul_err, vel_err, np.array(pos_err)])
    sdv = sd[["roll", "pitch", "heading", "VN", "VE", "VD", "north", "east", "down"]].to_numpy()
    name = "pyins (GPS position + velocity)" if velocity else "pyins (GPS position)"
    return RunResult(name, seq.t_s[sel], err, sdv, runtime)
