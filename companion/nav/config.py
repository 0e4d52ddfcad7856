"""Settings of the navigation core (plain dataclasses; the TOML loader lives outside the core)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .imu_profiles import PAPER, profile
from .rotation import C_B_C_NOSE


@dataclass
class ImuNoiseConfig:
    """Continuous-time IMU noise densities; by default the paper's (companion/nav/imu_profiles.py). ``profile``
    names the profile they were set from (explicit values may since have overridden single ones)."""

    profile: str = "paper"
    gyro_noise_rps_per_sqrt_hz: float = PAPER.gyro_noise_rps_per_sqrt_hz
    accel_noise_mps2_per_sqrt_hz: float = PAPER.accel_noise_mps2_per_sqrt_hz
    gyro_bias_rw_rps_per_sqrt_s: float = PAPER.gyro_bias_rw_rps_per_sqrt_s
    accel_bias_rw_mps2_per_sqrt_s: float = PAPER.accel_bias_rw_mps2_per_sqrt_s


@dataclass
class InitialSigmaConfig:
    """1σ of the initial errors (the paper's P0, reordered per docs/design.md §3.5)."""

    pos_ne_m: float = 18.5  # 0.01' of latitude
    pos_d_m: float = 2.0
    vel_mps: float = 2.0
    roll_pitch_rad: float = 0.2
    yaw_rad: float = 0.2
    gyro_bias_rps: float = PAPER.gyro_bias_sigma_rps
    accel_bias_mps2: float = PAPER.accel_bias_sigma_mps2
    # Initialization from a GPS fix (not used when the initial state is given, as in the experiment):
    vel_d_unmeasured_mps: float = 1.0  # vertical velocity when the receiver gives none (taken as 0)
    # The filter starts at the first 3D fix, with its heading unknown (tilt only) until a heading source gives
    # it (FilterConfig.heading). A first fix faster than this [m/s] gives it from the course over ground when
    # heading.from_course is on (fixed-wing; 0: never from the course).
    min_speed_mps: float = 3.0
    # Wait for such a fix instead (no tilt-only start): for vehicles whose course is their heading and whose
    # evaluation starts from it (the RTK car drive, companion/analysis/validation/rtk.py).
    wait_for_course: bool = False
    # 1σ of roll and pitch levelled from the mean specific force at a start slower than that (tilt only) [rad]
    levelled_roll_pitch_rad: float = 0.01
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
    # 1σ of the fix's time [s]: the receiver's latency is known only this well (0: exact, as simulated). Adds
    # the motion over it to R (companion/nav/gps.py): σ_t² v vᵀ to the position's, σ_t² a aᵀ to the velocity's.
    time_sd_s: float = 0.0


VISION_MODES = ("window", "pair")


@dataclass
class VisionConfig:
    enabled: bool = True
    # "window": a sliding window of clones, every frame's tracks used once, cloned or paired with the clone one
    # target baseline back (companion/nav/vision_control.py); "pair": the paper's one keyframe pair at a time (the
    # service's default: the window is not yet held to the multirotor flights, docs/vision_window.md).
    mode: str = "pair"
    window_length: int = 12  # clones the window holds at most (the oldest is marginalized to make room)
    C_b_c: np.ndarray = field(default_factory=lambda: C_B_C_NOSE.copy())
    lever_arm_b_m: tuple[float, float, float] = (0.3, 0.0, 0.0)
    min_tracks: int = 10
    min_inliers: int = 8
    min_baseline_m: float = 0.5  # below this the translation direction is meaningless (hover)
    target_baseline_m: float = 16.5  # fuse at the frame whose keyframe baseline is nearest this
    max_interval_s: float = 2.0  # ... or once the keyframe is this old (window: a clone is marginalized then)
    max_baseline_m: float = 60.0  # window: pairs longer than this are refused (tracks lost, the scene changed)
    max_off_axis_deg: float = 60.0  # refuse when the translation is this far from the optical axis (T_z ≈ 0)
    min_parallax: float = 1e-3
    # Refuse a solved direction whose 1σ exceeds this: past a few degrees the first-order covariance of
    # (u_T, v_T) no longer describes the errors (heavy tails on EuRoC's short pairs, docs/vision_window.md).
    max_direction_sd_deg: float = 90.0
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
class GsfConfig:
    """The Gaussian-sum yaw estimator (:mod:`.yaw_gsf`): PX4 EKF2's values, as densities at its 100 Hz rate."""

    enabled: bool = True
    models: int = 5
    accel_noise_mps2_per_sqrt_hz: float = 0.2  # PX4: 2 m/s² per 10 ms sample
    gyro_noise_rps_per_sqrt_hz: float = 0.01  # PX4: 0.1 rad/s per 10 ms sample
    min_sigma_vel_mps: float = 0.05  # floor on the GPS velocity σ
    step_s: float = 0.1  # the bank steps over IMU increments summed this long
    innovation_clip: float = 5.0  # innovations beyond this many σ are shortened to it (GPS spikes)
    min_weight: float = 1e-5  # no model's weight falls below this, so a wrongly favoured bank recovers
    accept_sd_rad: float = 0.087  # its yaw becomes the heading once its 1σ is below this (5°)


@dataclass
class HeadingConfig:
    """Where the heading comes from while it is unknown, in this order: a vision keyframe pair, the Gaussian-sum
    yaw estimator, the autopilot's ATTITUDE yaw (off by default), the course over ground (fixed-wing)."""

    # sd of the heading while unknown: the filter runs tilt only, its heading kept uncorrelated at this σ
    unknown_sd_rad: float = math.pi
    from_vision: bool = True  # a keyframe pair's translation direction against the GPS/INS displacement
    vision_min_sd_rad: float = 0.0175  # floor on that heading's 1σ (1°)
    gsf: GsfConfig = field(default_factory=GsfConfig)
    from_prior: bool = False  # the autopilot's ATTITUDE yaw (its compass), with prior_sd_rad
    prior_sd_rad: float = 0.26  # 15°: a compass on a drone is disturbed by its motors
    from_course: bool = True  # a first fix faster than init.min_speed_mps: the course (not for multirotors)


@dataclass
class FilterConfig:
    imu: ImuNoiseConfig = field(default_factory=ImuNoiseConfig)
    init: InitialSigmaConfig = field(default_factory=InitialSigmaConfig)
    gps: GpsConfig = field(default_factory=GpsConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    heading: HeadingConfig = field(default_factory=HeadingConfig)
    cov_interval_s: float = 0.1  # covariance propagated in steps this long (paper run vs 0.05 s: 1e-5 deg)
    max_imu_gap_s: float = 0.5  # a longer gap is reported and the strapdown history dropped
    # The velocity error's second-order term [δf×]φ as process noise: F_vφ = [f̂×] takes f̂ = Ĉ f from the
    # estimated attitude, whose tilt error makes a horizontal specific force that is not there, and heading then
    # looks observable from GPS velocity in straight flight (companion/nav/filter.py, ErrorStateFilter.flush). Off:
    # it makes the heading σ honest without vision, but with vision it slows the convergence from large initial
    # errors (docs/vision_window.md).
    tilt_heading_noise: bool = False


def apply_imu_profile(cfg: FilterConfig, name: str) -> FilterConfig:
    """Set the IMU densities, bias random walks and initial bias σ of ``cfg`` from the named profile (in place;
    returns ``cfg``). ValueError for an unknown name."""
    p = profile(name)
    imu = cfg.imu
    imu.profile = name
    imu.gyro_noise_rps_per_sqrt_hz = p.gyro_noise_rps_per_sqrt_hz
    imu.accel_noise_mps2_per_sqrt_hz = p.accel_noise_mps2_per_sqrt_hz
    imu.gyro_bias_rw_rps_per_sqrt_s = p.gyro_bias_rw_rps_per_sqrt_s
    imu.accel_bias_rw_mps2_per_sqrt_s = p.accel_bias_rw_mps2_per_sqrt_s
    cfg.init.gyro_bias_rps = p.gyro_bias_sigma_rps
    cfg.init.accel_bias_mps2 = p.accel_bias_sigma_mps2
    return cfg
