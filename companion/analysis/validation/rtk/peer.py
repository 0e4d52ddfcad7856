"""The peer: pyins on the same inputs, started from our initial state."""

from __future__ import annotations

import math
import time
import warnings

import numpy as np

from companion.nav.config import FilterConfig
from companion.nav.rotation import dcm_to_euler

from .inputs import DriveInputs
from .run import InitialState, Track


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
