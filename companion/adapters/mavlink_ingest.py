"""MAVLink → core types: the one place where autopilot units become SI.

RAW_IMU (ArduPilot): accel mG, gyro mrad/s, ``time_usec`` since boot. SCALED_IMU/2/3: the same units,
``time_boot_ms``. HIGHRES_IMU (PX4): SI floats, ``time_usec``; PX4 has already removed its own bias estimate,
so our bias states only absorb the residual (and see a step when PX4 re-estimates). GPS_RAW_INT: degE7,
altitude mm above MSL (used as the height coordinate throughout: gravity and the origin are consistent with it),
ground speed cm/s and course cdeg (no vertical velocity: the fix says so with NaN), accuracies in mm.
"""

from __future__ import annotations

import math

import numpy as np

from companion.adapters.samples import MAX_ACCEL_MPS2, MAX_GYRO_RPS, MAX_IMU_TIME_S, IngestResult, imu_reason
from companion.nav.earth import G0_MPS2
from companion.nav.types import GpsFix, ImuSample

__all__ = ["MAX_ACCEL_MPS2", "MAX_GYRO_RPS", "MAX_IMU_TIME_S", "ImuIngest", "IngestResult", "gps_fix", "imu_time_s"]

MG_TO_MPS2 = G0_MPS2 / 1000.0
MRAD_TO_RAD = 1e-3
DEGE7_TO_RAD = math.radians(1e-7)
UINT16_UNKNOWN = 65535
EPOCH_LIKE_US = 10**15  # ≈ 2001 in UNIX µs; boot times are far smaller

IMU_MESSAGES = ("RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU")
IMU_AUTO = "auto"  # imu.message: chosen from the autopilot's HEARTBEAT and from what arrives


def imu_time_s(msg) -> float:
    """The sensor time [s] of any IMU message of :data:`IMU_MESSAGES` (RAW_IMU, HIGHRES_IMU: µs; SCALED_*: ms)."""
    return msg.time_usec * 1e-6 if msg.get_type() in ("RAW_IMU", "HIGHRES_IMU") else msg.time_boot_ms * 1e-3


class ImuIngest:
    """Converts the configured IMU message into :class:`ImuSample` (rates × interval from the timestamps)."""

    def __init__(self, message: str = "RAW_IMU", instance: int = 0, nominal_rate_hz: float = 100.0) -> None:
        if message not in IMU_MESSAGES:
            raise ValueError(f"unknown IMU message {message!r}; choose from {', '.join(IMU_MESSAGES)}")
        self.message = message
        self.instance = instance
        self.nominal_dt_s = 1.0 / nominal_rate_hz
        self._last_t: float | None = None

    def reset(self) -> None:
        self._last_t = None

    def accepts(self, msg) -> bool:
        if msg.get_type() != self.message:
            return False
        # RAW_IMU and HIGHRES_IMU carry an instance id; SCALED_IMU2/3 are instances by name.
        return getattr(msg, "id", 0) == self.instance or self.message.startswith("SCALED")

    def convert(self, msg) -> IngestResult:
        kind = self.message
        # Scalars, not tuples: this runs on every sample and each container costs more than the arithmetic.
        if kind == "HIGHRES_IMU":
            t = msg.time_usec * 1e-6
            ax, ay, az = msg.xacc, msg.yacc, msg.zacc
            gx, gy, gz = msg.xgyro, msg.ygyro, msg.zgyro
        else:
            t = msg.time_usec * 1e-6 if kind == "RAW_IMU" else msg.time_boot_ms * 1e-3
            ax, ay, az = msg.xacc * MG_TO_MPS2, msg.yacc * MG_TO_MPS2, msg.zacc * MG_TO_MPS2
            gx, gy, gz = msg.xgyro * MRAD_TO_RAD, msg.ygyro * MRAD_TO_RAD, msg.zgyro * MRAD_TO_RAD
        why = imu_reason(t, ax, ay, az, gx, gy, gz)
        if why != "ok":
            return IngestResult(None, why)
        last = self._last_t
        dt = t - last if last is not None else self.nominal_dt_s
        if not 0.0 < dt <= 0.5:
            dt = self.nominal_dt_s  # the navigator sees the timestamp and decides (gap, duplicate, reboot)
        if last is None or t > last or t < last - 1.0:
            self._last_t = t
        # ImuSample.from_rate_sample, with the products taken on floats
        sample = ImuSample(t, dt, np.array((gx * dt, gy * dt, gz * dt)), np.array((ax * dt, ay * dt, az * dt)), True)
        return IngestResult(sample, "ok")


def gps_fix(msg, imu_time_s: float | None, epoch_delay_s: float = 0.2, delay_s: float = 0.0) -> IngestResult:
    """GPS_RAW_INT → :class:`GpsFix`. A fix stamped in boot time (ArduPilot: when its driver received it) is put
    ``delay_s`` before its stamp (the receiver's latency: ArduPilot's GPS1_DELAY_MS, PX4's EKF2_GPS_DELAY; 0 for a
    stamp at the measurement). A fix stamped with UNIX time is put at the latest IMU time minus ``epoch_delay_s``."""
    if msg.fix_type < 3:
        return IngestResult(None, "no_3d_fix")
    if msg.time_usec >= EPOCH_LIKE_US:
        if imu_time_s is None:
            return IngestResult(None, "no_time_reference")
        t = imu_time_s - epoch_delay_s
    else:
        t = msg.time_usec * 1e-6 - delay_s
    if msg.vel == UINT16_UNKNOWN or msg.cog == UINT16_UNKNOWN:
        vel = np.array([np.nan, np.nan, np.nan])
    else:
        v = msg.vel * 0.01
        cog = math.radians(msg.cog * 0.01)
        vel = np.array([v * math.cos(cog), v * math.sin(cog), np.nan])

    def acc(field: str) -> float | None:
        x = getattr(msg, field, 0)
        return x * 1e-3 if x and x != 0xFFFFFFFF else None

    fix = GpsFix(
        t,
        msg.lat * DEGE7_TO_RAD,
        msg.lon * DEGE7_TO_RAD,
        msg.alt * 1e-3,
        vel,
        int(msg.fix_type),
        acc("h_acc"),
        acc("v_acc"),
        acc("vel_acc"),
        int(msg.satellites_visible),
    )
    return IngestResult(fix, "ok")
