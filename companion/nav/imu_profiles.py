"""IMU profiles: one table of noise densities, bias random walks and initial bias σ per kind of IMU (pure data).

The filter wants continuous-time densities. Autopilot EKFs state their process noise as a 1σ rate or specific
force per prediction step of length dt (ArduPilot EKF3: ``dAngVar = (dt·GYRO_P_NSE)²``, dt = EKF_TARGET_DT = 12 ms;
ArduPilot EKF2 and PX4 EKF2: dt = 10 ms), so a density is σ·√dt; their bias process noise q [rad/s², m/s³] enters
as ``(dt²·q)²`` per step on the delta-angle (delta-velocity) bias, i.e. a bias random walk of q·√dt per √s.
Datasheet densities are quoted in °/s/√Hz and µg/√Hz. Every value below names its source and conversion; why
the chosen values sit where they do, measured on a real flight, is in docs/results.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .earth import G0_MPS2

DEG = math.pi / 180.0


@dataclass(frozen=True)
class ImuProfile:
    """Densities [per √Hz], bias random walks [per √s] and the initial bias 1σ the filter assumes for one IMU."""

    summary: str
    gyro_noise_rps_per_sqrt_hz: float
    accel_noise_mps2_per_sqrt_hz: float
    gyro_bias_rw_rps_per_sqrt_s: float
    accel_bias_rw_mps2_per_sqrt_s: float
    gyro_bias_sigma_rps: float  # initial bias uncertainty (residual after the autopilot's calibration)
    accel_bias_sigma_mps2: float


# The paper's IMU: 0.01 rad/s and 0.1 mg per 100 Hz sample (σ·√dt, dt = 0.01 s), bias priors 1 mrad/s and 1 mg.
PAPER = ImuProfile(
    summary="the paper's IMU (simulation, experiment)",
    gyro_noise_rps_per_sqrt_hz=0.01 * math.sqrt(0.01),  # 1.0e-3
    accel_noise_mps2_per_sqrt_hz=0.1e-3 * G0_MPS2 * math.sqrt(0.01),  # 9.8e-5
    gyro_bias_rw_rps_per_sqrt_s=1e-6,
    accel_bias_rw_mps2_per_sqrt_s=1e-5,
    gyro_bias_sigma_rps=1.0e-3,
    accel_bias_sigma_mps2=1.0e-3 * G0_MPS2,
)

PROFILES: dict[str, ImuProfile] = {
    # A Pixhawk-class MEMS IMU (ICM-42688-P, BMI088, ICM-20689, ...) on a multirotor, sampled by the autopilot.
    # Datasheet white noise alone (ICM-42688-P: 0.0028 °/s/√Hz = 4.9e-5 rad/s/√Hz and 70 µg/√Hz = 6.9e-4 m/s²/√Hz;
    # BMI088: 0.014 °/s/√Hz = 2.4e-4 and 175 µg/√Hz = 1.7e-3) is 10-50× below what the autopilots' own filters
    # assume in flight, where vibration, coning and sculling dominate; the values are theirs.
    "pixhawk": ImuProfile(
        summary="Pixhawk-class MEMS IMU on a multirotor (ArduPilot/PX4 EKF defaults)",
        # ArduPilot EKF2 copter EK2_GYRO_P_NSE 0.03 rad/s × √0.01 s = 3.0e-3 (EKF3 / PX4 EKF2_GYR_NOISE 0.015 rad/s
        # give 1.5-1.6e-3; the real ArduCopter flight fits the EKF2 value: docs/results.md)
        gyro_noise_rps_per_sqrt_hz=0.03 * math.sqrt(0.01),
        # EK3_ACC_P_NSE = EKF2_ACC_NOISE = 0.35 m/s² × √0.01 s = 0.035 (EKF3's 12 ms step: 0.038)
        accel_noise_mps2_per_sqrt_hz=0.35 * math.sqrt(0.01),
        # EK3_GBIAS_P_NSE = EKF2_GYR_B_NOISE = 1e-3 rad/s² × √0.01 s = 1e-4 rad/s/√s
        gyro_bias_rw_rps_per_sqrt_s=1e-3 * math.sqrt(0.01),
        # EKF2_ACC_B_NOISE = 3e-3 m/s³ × √0.01 s = 3e-4 m/s²/√s (EK3_ABIAS_P_NSE 2e-2 would give 2.2e-3)
        accel_bias_rw_mps2_per_sqrt_s=3e-3 * math.sqrt(0.01),
        # 0.5 °/s: the accuracy ArduPilot's EKF3 assumes of its start-up gyro calibration (resetGyroBias), and the
        # ICM-42688-P's zero-rate offset after board soldering (±0.5 °/s)
        gyro_bias_sigma_rps=0.5 * DEG,
        # 2 mg = 0.02 m/s²: the residual of the autopilot's accelerometer calibration (ArduPilot and PX4 refuse to
        # arm without one) as the sensor warms: BMI088 zero-g drift 0.2 mg/K × 10 K. Not the EKFs' 0.2 m/s²
        # (EKF2_ABIAS_INIT; EKF3 0.2 × INS_ACC_BIAS_LIM 1 m/s²), the uncalibrated ±20 mg offset: without a compass,
        # horizontal bias and tilt separate only in manoeuvres, and that prior turns into 1-2° of roll
        # (docs/results.md)
        accel_bias_sigma_mps2=0.02,
    ),
    "paper": PAPER,
    # The paper's IMU as it arrives in MAVLink RAW_IMU: rounded to 1 mG, σ = 1 mG/√12 = 2.83e-3 m/s² per 100 Hz
    # sample, added to 0.98e-3: √(2.83² + 0.98²)e-3 × √0.01 s = 3.0e-4 m/s²/√Hz (the 1 mrad/s gyro rounding,
    # 2.9e-5 rad/s/√Hz, is lost in 1e-3). The service's default before profiles; what the simulator flies.
    "paper-raw-imu": ImuProfile(
        summary="the paper's IMU through RAW_IMU's 1 mG rounding (simulated flights)",
        gyro_noise_rps_per_sqrt_hz=1e-3,
        accel_noise_mps2_per_sqrt_hz=3e-4,
        gyro_bias_rw_rps_per_sqrt_s=PAPER.gyro_bias_rw_rps_per_sqrt_s,
        accel_bias_rw_mps2_per_sqrt_s=PAPER.accel_bias_rw_mps2_per_sqrt_s,
        gyro_bias_sigma_rps=PAPER.gyro_bias_sigma_rps,
        accel_bias_sigma_mps2=PAPER.accel_bias_sigma_mps2,
    ),
    # A badly isolated autopilot on a vibrating multirotor, 50 Hz DataFlash samples: what config/arducopter_log.toml
    # was tuned to before profiles (10× the paper's gyro, ~300× its accelerometer density).
    "multirotor-vibration": ImuProfile(
        summary="MEMS IMU on a strongly vibrating multirotor (hand-tuned on a real ArduCopter log)",
        gyro_noise_rps_per_sqrt_hz=0.01,
        accel_noise_mps2_per_sqrt_hz=0.3,
        gyro_bias_rw_rps_per_sqrt_s=1e-5,
        accel_bias_rw_mps2_per_sqrt_s=1e-3,
        gyro_bias_sigma_rps=PAPER.gyro_bias_sigma_rps,
        accel_bias_sigma_mps2=PAPER.accel_bias_sigma_mps2,
    ),
}
DEFAULT_PROFILE = "pixhawk"


def profile(name: str) -> ImuProfile:
    """The named profile; ValueError naming the known ones."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown IMU profile {name!r}: one of {', '.join(PROFILES)}") from None
