"""ArduPilot DataFlash (.bin) records → core types: the one place their units and time fields are handled.

IMU/IMU2/IMU3: GyrX.. [rad/s], AccX.. [m/s²] (SI already), time ``TimeUS`` or (older logs) ``TimeMS`` since
boot. GPS: ``Status`` ≥ 3 is a 3D fix; Lat/Lng [deg], Alt [m above MSL], Spd [m/s] ground speed, GCrs [deg],
VZ [m/s, down positive as in ArduPilot's NED]; boot time ``TimeUS`` or (older logs) ``T`` [ms] — in those
logs ``TimeMS`` is the GPS time of week. ATT/AHR2 Roll/Pitch/Yaw [deg]: the autopilot's own attitude, a peer.
"""

from __future__ import annotations

import math

import numpy as np

from companion.adapters.samples import IngestResult, imu_reason
from companion.nav.types import GpsFix, ImuSample

IMU_TYPES = ("IMU", "IMU2", "IMU3")


def boot_time_s(msg) -> float | None:
    """Boot time [s] of a DataFlash record (a pymavlink DFMessage, or its ``to_dict()``); None if it has none."""
    if isinstance(msg, dict):
        field, mtype = msg.get, msg.get("mavpackettype")
    else:  # one field at a time: to_dict() formats every field of the record (a third of a replay's parse time)
        field, mtype = (lambda name: getattr(msg, name, None)), msg.get_type()
    if (us := field("TimeUS")) is not None:
        return us * 1e-6
    ms = field("T") if mtype == "GPS" else field("TimeMS")
    return ms * 1e-3 if ms is not None else None


class DataflashImu:
    """IMU records of one instance → :class:`ImuSample` (rates × interval from the timestamps), gated as the
    MAVLink IMU is (:func:`companion.adapters.samples.imu_reason`)."""

    def __init__(self, instance: int = 0, nominal_rate_hz: float = 50.0) -> None:
        self.type = IMU_TYPES[instance] if instance < len(IMU_TYPES) else "IMU"
        self.instance = instance
        self._last: float | None = None
        self._nominal = 1.0 / nominal_rate_hz

    def accepts(self, msg) -> bool:
        t = msg.get_type()
        if t != "IMU":
            return t == self.type
        # Newer logs put every instance in IMU with an instance field I.
        return getattr(msg, "I", 0) == self.instance if self.type == "IMU" or hasattr(msg, "I") else False

    def convert(self, msg) -> IngestResult:
        t = boot_time_s(msg)
        g = (msg.GyrX, msg.GyrY, msg.GyrZ)
        a = (msg.AccX, msg.AccY, msg.AccZ)
        why = "malformed" if t is None else imu_reason(t, *a, *g)
        if why != "ok":
            return IngestResult(None, why)
        dt = t - self._last if self._last is not None else self._nominal
        if not 0.0 < dt <= 0.5:
            dt = self._nominal
        if self._last is None or t > self._last:
            self._last = t
        return IngestResult(ImuSample.from_rate_sample(t, dt, np.array(g, float), np.array(a, float)), "ok")


def gps_time_s(msg, delay_s: float = 0.2) -> float | None:
    """The time of a GPS record's fix [s, boot]: the record is stamped when the autopilot received it, the fix is
    ``delay_s`` older (ArduPilot's GPS_DELAY_MS is 220 ms for u-blox receivers). None: the record has no time."""
    t = boot_time_s(msg)
    return None if t is None else t - delay_s


def dataflash_gps(msg, delay_s: float = 0.2) -> IngestResult:
    """A GPS record → GpsFix at :func:`gps_time_s`; dropped (the reason) without a time ("malformed") or without
    a 3D fix ("no_3d_fix"), as GPS_RAW_INT is."""
    t = gps_time_s(msg, delay_s)
    if t is None:
        return IngestResult(None, "malformed")
    if int(msg.Status) < 3:
        return IngestResult(None, "no_3d_fix")
    spd, crs = float(msg.Spd), math.radians(float(msg.GCrs))
    vz = float(getattr(msg, "VZ", float("nan")))
    hacc = getattr(msg, "HAcc", None)
    fix = GpsFix(
        t,
        math.radians(float(msg.Lat)),
        math.radians(float(msg.Lng)),
        float(msg.Alt),
        np.array([spd * math.cos(crs), spd * math.sin(crs), vz]),
        int(msg.Status),
        float(hacc) if hacc else None,
        None,
        None,
        int(getattr(msg, "NSats", 0)),
    )
    return IngestResult(fix, "ok")
