"""What every input adapter (MAVLink, DataFlash, ULog) hands the service: a sample in the core's types, or the
reason it was dropped; and the plausibility gate every IMU source shares, so that a corrupt sample is refused and
counted alike from a link and from any log (:meth:`companion.onboard.service.CompanionService.take`)."""

from __future__ import annotations

import math
from typing import NamedTuple

from companion.nav.earth import G0_MPS2
from companion.nav.types import GpsFix, ImuSample

MAX_ACCEL_MPS2 = 16 * G0_MPS2  # beyond the range of any flight IMU setting: a corrupt sample
MAX_GYRO_RPS = 30.0  # rad/s: RAW_IMU saturates at 32.8; real rates beyond 1700 deg/s are corrupt samples
# No IMU clock (boot or UNIX) gets near 2^53 µs (285 years); beyond it float seconds lose microseconds and the
# outputs stamped in µs (uint64) or ns (TIMESYNC, int64) overflow a little later: a corrupt time_usec.
MAX_IMU_TIME_S = 2**53 * 1e-6


class IngestResult(NamedTuple):  # a tuple: made for every sample, and cheaper than a dataclass
    sample: ImuSample | GpsFix | None
    reason: str  # "ok" or why the input was dropped: counted as "imu.<reason>" / "gps.<reason>"


def imu_reason(t: float, ax: float, ay: float, az: float, gx: float, gy: float, gz: float) -> str:
    """Why an IMU reading [s, m/s², rad/s] is not a sample ("malformed", "absurd", "bad_time"), or "ok"."""
    if not math.isfinite(t + ax + ay + az + gx + gy + gz):  # a sum is finite only if every term is (inf − inf: NaN)
        return "malformed"
    if max(abs(ax), abs(ay), abs(az)) > MAX_ACCEL_MPS2 or max(abs(gx), abs(gy), abs(gz)) > MAX_GYRO_RPS:
        return "absurd"
    if t > MAX_IMU_TIME_S:
        return "bad_time"
    return "ok"
