"""Our filter on the sequence (:func:`run_navigator`): its settings, initial state and scored run."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from companion.nav import state as st
from companion.nav.config import FilterConfig, GpsConfig, ImuNoiseConfig, InitialSigmaConfig, VisionConfig
from companion.nav.navigator import Navigator
from companion.nav.rotation import euler_to_dcm, wrap_pi
from companion.nav.types import AidStatus, GpsFix, NavState, TrackFrame

from .data import (
    ACCEL_BIAS_SIGMA_MPS2,
    BIAS_RW_INFLATION,
    GPS_SIGMA_POS_M,
    GPS_SIGMA_VEL_MPS,
    GYRO_BIAS_SIGMA_RPS,
    IMU_NOISE_INFLATION,
    INITIAL_LEVEL_SIGMA_RAD,
    INITIAL_YAW_SIGMA_RAD,
    LEVEL_WINDOW_S,
    VISION_INTERVAL_S,
    VISION_MIN_BASELINE_M,
    VISION_SIGMA_SCALE,
    VISION_WINDOW_MAX_DIRECTION_SD_DEG,
    Array,
    Sequence,
    imu_samples,
)


# -- filters ------------------------------------------------------------------------------------------------
def validation_config(seq: Sequence, vision: bool, mode: str = "pair") -> FilterConfig:
    """FilterConfig for this dataset (see the module docstring for why the defaults do not fit); ``mode``: the
    vision mode, "pair" (the single keyframe pair) or "window" (the sliding window of clones)."""
    # imu0_sensor.yaml (continuous-time densities).
    gyro_nd, gyro_rw, accel_nd, accel_rw = 1.6968e-4, 1.9393e-5, 2.0e-3, 3.0e-3
    return FilterConfig(
        imu=ImuNoiseConfig(
            gyro_noise_rps_per_sqrt_hz=gyro_nd * IMU_NOISE_INFLATION,
            accel_noise_mps2_per_sqrt_hz=accel_nd * IMU_NOISE_INFLATION,
            gyro_bias_rw_rps_per_sqrt_s=gyro_rw * BIAS_RW_INFLATION,
            accel_bias_rw_mps2_per_sqrt_s=accel_rw * BIAS_RW_INFLATION,
        ),
        init=InitialSigmaConfig(
            pos_ne_m=GPS_SIGMA_POS_M,
            pos_d_m=GPS_SIGMA_POS_M,
            vel_mps=0.1,
            roll_pitch_rad=INITIAL_LEVEL_SIGMA_RAD,
            yaw_rad=INITIAL_YAW_SIGMA_RAD,
            gyro_bias_rps=GYRO_BIAS_SIGMA_RPS,
            accel_bias_mps2=ACCEL_BIAS_SIGMA_MPS2,
            min_speed_mps=0.0,
        ),
        gps=GpsConfig(
            sigma_pos_ne_m=GPS_SIGMA_POS_M,
            sigma_pos_d_m=GPS_SIGMA_POS_M,
            sigma_vel_mps=GPS_SIGMA_VEL_MPS,
            min_sigma_pos_m=0.3,
        ),
        vision=VisionConfig(
            enabled=vision,
            mode=mode,
            C_b_c=seq.cam0.C_b_c,
            lever_arm_b_m=tuple(float(x) for x in seq.cam0.lever_arm_b_m),
            min_baseline_m=VISION_MIN_BASELINE_M,
            target_baseline_m=1.0,
            max_interval_s=VISION_INTERVAL_S,
            sigma_scale=VISION_SIGMA_SCALE,
            max_direction_sd_deg=VISION_WINDOW_MAX_DIRECTION_SD_DEG if mode == "window" else 90.0,
        ),
    )


def initial_state(seq: Sequence, cfg: FilterConfig, gps0: GpsFix, yaw_error_rad: float) -> tuple[NavState, Array]:
    """The common initial state (module docstring): first fix, at rest, levelled, heading off by the error."""
    n = int(np.searchsorted(seq.imu_t_s, LEVEL_WINDOW_S))
    f_b = seq.accel_b_mps2[:n].mean(axis=0)
    roll = math.atan2(-f_b[1], -f_b[2])
    pitch = math.atan2(f_b[0], math.hypot(f_b[1], f_b[2]))
    yaw = float(seq.euler_rad[0, 2]) + yaw_error_rad
    nav = NavState(0.0, gps0.lat_rad, gps0.lon_rad, gps0.alt_m, np.zeros(3), euler_to_dcm(roll, pitch, yaw))
    from companion.nav.filter import initial_covariance

    return nav, initial_covariance(cfg)


@dataclass
class RunResult:
    name: str
    t: Array  # truth epochs scored
    err: Array  # (N, 9): roll, pitch, yaw [deg], velocity NED [m/s], position NED [m]
    sd: Array  # (N, 9): the filter's 1σ of the same
    runtime_s: float
    counters: dict[str, int] = field(default_factory=dict)
    statuses: list[AidStatus] = field(default_factory=list)
    bias_gyro_err: Array | None = None  # (N, 3) estimate − reference [rad/s], body axes

    @property
    def heading_nees(self) -> Array:
        return (self.err[:, 2] / self.sd[:, 2]) ** 2


def run_navigator(
    seq: Sequence,
    cfg: FilterConfig,
    gps: list[GpsFix],
    frames: list[TrackFrame],
    t_end_s: float,
    yaw_error_rad: float,
    name: str,
) -> RunResult:
    """Our Navigator on the real IMU with the synthesized GPS (and tracks when vision is enabled)."""
    t_start = time.perf_counter()
    init, P0 = initial_state(seq, cfg, gps[0], yaw_error_rad)
    nav = Navigator(cfg, initial=init, P0=P0)
    imu = imu_samples(seq, t_end_s)
    events: list[tuple[float, int, object]] = [(s.time_s, 0, s) for s in imu]
    events += [(f.time_s, 1, f) for f in gps[1:]]
    if cfg.vision.enabled:
        events += [(f.time_s, 2, f) for f in frames if f.time_s <= t_end_s + 1e-9]
    events.sort(key=lambda e: (e[0], e[1]))
    score = {int(k): j for j, k in enumerate(seq.imu_index) if seq.t_s[j] <= t_end_s + 1e-9}
    rows_t, rows_err, rows_sd, rows_bg = [], [], [], []
    statuses: list[AidStatus] = []

    def record(j: int) -> None:
        est = nav.estimate()
        f = nav.filter
        assert est is not None and f is not None
        tr = seq.truth_nav(j)
        dx = st.error(f.nav, tr)
        eul = np.degrees(wrap_pi(est.euler_rad - seq.euler_rad[j]))
        rows_t.append(float(seq.t_s[j]))
        rows_err.append(np.concatenate([eul, dx[st.VEL], dx[st.POS]]))
        rows_sd.append(np.concatenate([np.degrees(est.sd_euler_rad), est.sd_vel_n_mps, est.sd_pos_n_m]))
        rows_bg.append(dx[st.BG])

    record(0)
    imu_k = 0
    for _, kind, item in events:
        if kind == 0:
            nav.imu(item)  # type: ignore[arg-type]
            imu_k += 1
            j = score.get(imu_k)
            if j is not None:
                record(j)
                statuses.extend(nav.pop_statuses())
        elif kind == 1:
            nav.gps(item)  # type: ignore[arg-type]
        else:
            nav.frame(item)  # type: ignore[arg-type]
    statuses.extend(nav.pop_statuses())
    runtime = time.perf_counter() - t_start
    counters = {k: v for k, v in sorted(nav.counters.items()) if k.startswith(("vision.", "gps_", "filter."))}
    return RunResult(
        name,
        np.array(rows_t),
        np.array(rows_err),
        np.array(rows_sd),
        runtime,
        counters,
        statuses,
        np.array(rows_bg),
    )
