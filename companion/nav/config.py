"""Settings of the navigation core (plain dataclasses; the TOML loader lives outside the core)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .earth import G0_MPS2
from .rotation import C_B_C_NOSE


@dataclass
class ImuNoiseConfig:
    """Continuous-time IMU noise densities. The paper's 0.01 rad/s and 0.1 mg per 100 Hz sample are σ·√dt."""

    gyro_noise_rps_per_sqrt_hz: float = 0.01 / math.sqrt(100.0)
    accel_noise_mps2_per_sqrt_hz: float = 0.1e-3 * G0_MPS2 / math.sqrt(100.0)
    gyro_bias_rw_rps_per_sqrt_s: float = 1e-6
    accel_bias_rw_mps2_per_sqrt_s: float = 1e-5


@dataclass
class InitialSigmaConfig:
    """1σ of the initial errors (the paper's P0, reordered per docs/design.md §3.5)."""

    pos_ne_m: float = 18.5  # 0.01' of latitude
    pos_d_m: float = 2.0
    vel_mps: float = 2.0
    roll_pitch_rad: float = 0.2
    yaw_rad: float = 0.2
    gyro_bias_rps: float = 1.0e-3
    accel_bias_mps2: float = 1.0e-3 * G0_MPS2
    # Initialization from a GPS fix (not used when the initial state is given, as in the experiment):
    vel_d_unmeasured_mps: float = 1.0  # vertical velocity when the receiver gives none (taken as 0)
    # Heading comes from the course over ground, so initialize only once the vehicle moves this fast [m/s]
    # (0: initialize at once, heading unknown until it moves).
    min_speed_mps: float = 3.0
    from_fix_sigma_scale: float = 1.5  # position/velocity σ = this × the fix's accuracy


@dataclass
class GpsConfig:
    lever_arm_b_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sigma_pos_ne_m: float = 3.7  # used when the receiver reports no accuracy
    sigma_pos_d_m: float = 1.0
    sigma_vel_mps: float = 0.1
    min_sigma_pos_m: float = 0.3  # floor on reported accuracies (receivers are optimistic)
    min_sigma_vel_mps: float = 0.05
    gate_prob: float = 0.9999  # χ² gate probability for position and velocity
    max_delay_s: float = 0.5  # older fixes are rejected as stale
    gate_timeout_s: float = 3.0  # after this long rejected, fuse with inflated noise


@dataclass
class VisionConfig:
    enabled: bool = True
    C_b_c: np.ndarray = field(default_factory=lambda: C_B_C_NOSE.copy())
    lever_arm_b_m: tuple[float, float, float] = (0.3, 0.0, 0.0)
    min_tracks: int = 10
    min_inliers: int = 8
    min_baseline_m: float = 0.5  # below this the translation direction is meaningless (hover)
    target_baseline_m: float = 16.5  # fuse at the frame whose keyframe baseline is nearest this
    max_interval_s: float = 2.0  # ... or once the keyframe is this old
    max_off_axis_deg: float = 60.0  # refuse when the translation is this far from the optical axis (T_z ≈ 0)
    min_parallax: float = 1e-3
    min_flow_sigmas: float = 5.0  # tracks whose flow is below this many noise σ carry no direction
    estimate_rotation: bool = True  # 5-DOF joint solve (beyond the paper); False: eq. 3 with the gyro R_c
    ransac_iters: int = 64
    inlier_chi2: float = 9.0
    gate_prob: float = 0.999
    iterations: int = 4  # iterated update (IEKF) for large initial heading errors
    sigma_scale: float = 1.0  # inflate the reported pixel noise (real trackers)
    max_delay_s: float = 0.5
    # Vision rejected by the gate for this long: the heading, not the camera, is likely wrong (a first fusion
    # made while the tilt was still tens of degrees off). Its uncertainty is reset to init.yaw_rad.
    gate_timeout_s: float = 5.0


@dataclass
class FilterConfig:
    imu: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    init: InitialSigmaConfig = field(default_factory=InitialSigmaConfig)
    gps: GpsConfig = field(default_factory=GpsConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    cov_interval_s: float = 0.1  # covariance propagated in steps this long (paper run vs 0.05 s: 1e-5 deg)
    max_imu_gap_s: float = 0.5  # a longer gap is reported and the strapdown history dropped
