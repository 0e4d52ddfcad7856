"""ArduPilot DataFlash (.bin) records → core types: the one place their units and time fields are handled.

IMU/IMU2/IMU3: GyrX.. [rad/s], AccX.. [m/s²] (SI already), time ``TimeUS`` or (older logs) ``TimeMS`` since
boot; one instance (:class:`DataflashImu`) or, where a log has IMU, IMU2 and IMU3 records at the same
instants, their blend (:class:`DataflashImuBlend`). GPS: ``Status`` ≥ 3 is a 3D fix; Lat/Lng [deg], Alt [m
above MSL], Spd [m/s] ground speed, GCrs [deg], VZ [m/s, down positive as in ArduPilot's NED]; boot time
``TimeUS`` or (older logs) ``T`` [ms] — in those logs ``TimeMS`` is the GPS time of week. ATT/AHR2
Roll/Pitch/Yaw [deg]: the autopilot's own attitude, a peer.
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


def record_interval(t: float, last: float | None, nominal_s: float) -> tuple[float, float]:
    """(the interval an IMU record at ``t`` covers, the new last time): since the last kept record, or the nominal
    interval for the first record and for a gap out of (0, 0.5] s; a record older than the last keeps it."""
    dt = t - last if last is not None else nominal_s
    if not 0.0 < dt <= 0.5:
        dt = nominal_s
    return dt, t if last is None or t > last else last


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
        dt, self._last = record_interval(t, self._last, self._nominal)
        return IngestResult(ImuSample.from_rate_sample(t, dt, np.array(g, float), np.array(a, float)), "ok")


def gps_time_s(msg, delay_s: float = 0.2) -> float | None:
    """The time of a GPS record's fix [s, boot]: the record is stamped with the autopilot's clock when it was
    written, once a new fix had arrived (ArduPilot 3.3's ``Log_Write_GPS``: ``apm_time = millis()``, in the main
    loop), so the fix is the receiver's latency older, ``delay_s`` (the log's EKF_POS_DELAY / EKF_VEL_DELAY in
    ArduPilot 3.3, GPS_DELAY_MS or GPS1_DELAY_MS later; 220 ms for u-blox receivers). None: the record has no
    time."""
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


class DataflashImuBlend:
    """IMU, IMU2 and IMU3 records of one instant → one :class:`ImuSample`: the instances aligned to the first and
    weighted, per axis, by the inverse of their own noise.

    DataFlash IMU records are snapshots of each sensor's filtered output at the logging rate (about 50 Hz), so the
    vibration each sensor sees above half that rate is aliased into it; on a multirotor it differs from sensor to
    sensor by an order of magnitude (docs/results.md: the real ArduCopter log's first gyro, x axis). Each
    instance's noise variance per axis comes from the running variances of the pairwise differences
    (three-cornered hat: σ₁² = (v₁₂ + v₁₃ − v₂₃)/2); with two instances they weigh equally. Each instance's
    slowly varying offset to the first is removed before weighting, so a change of weights is not a step of
    bias. A record set with an implausible instance is dropped with its reason (:func:`imu_reason`), as a
    record set missing an instance is ("incomplete").
    """

    def __init__(self, types: tuple[str, ...] = IMU_TYPES, nominal_rate_hz: float = 50.0,
                 noise_window_s: float = 10.0, offset_window_s: float = 30.0) -> None:  # fmt: skip
        self.types = tuple(types)
        self._index = {t: k for k, t in enumerate(self.types)}
        n = len(self.types)
        self._nominal = 1.0 / nominal_rate_hz
        self._noise_window_s = noise_window_s
        self._offset_window_s = offset_window_s
        self._rows = np.empty((n, 6))  # the current instant's gyro, accelerometer per instance
        self._seen: set[str] = set()  # the instances of it arrived
        self._time: float | None = None
        self._last: float | None = None
        self._offset = np.zeros((n, 6))  # each instance minus the first, slowly varying
        self._pair_var = np.zeros((3, 6))  # running variances of the offset-free pair differences (_P0, _P1)
        self._n = 0  # record sets seen (the running means start as plain means)
        self.weights = np.full((n, 6), 1.0 / n)

    def accepts(self, msg) -> bool:
        return msg.get_type() in self._index

    def convert(self, msg) -> IngestResult | None:
        """The blended sample once every instance of an instant has arrived; None while the set is incomplete.
        A set left incomplete by a record of a later instant is dropped ("incomplete")."""
        t = boot_time_s(msg)
        if t is None:
            return IngestResult(None, "malformed")
        dropped = None
        if self._time is not None and t != self._time:
            dropped = IngestResult(None, "incomplete")
            self._seen.clear()
        self._time = t
        self._rows[self._index[msg.get_type()]] = (msg.GyrX, msg.GyrY, msg.GyrZ, msg.AccX, msg.AccY, msg.AccZ)
        self._seen.add(msg.get_type())
        if len(self._seen) < len(self.types):
            return dropped
        rows, self._rows, self._time = self._rows, np.empty_like(self._rows), None
        self._seen.clear()
        for r in rows.tolist():
            why = imu_reason(t, *r[3:], *r[:3])
            if why != "ok":
                return IngestResult(None, why)
        dt, self._last = record_interval(t, self._last, self._nominal)
        out = self._blend(rows, dt)
        return IngestResult(ImuSample.from_rate_sample(t, dt, out[:3], out[3:]), "ok")

    # The three pairs (0, 1), (0, 2), (1, 2), and per instance i its two pairs and the third: σᵢ² = (vᵢⱼ + vᵢₖ − vⱼₖ)/2
    _P0, _P1 = np.array([0, 0, 1]), np.array([1, 2, 2])
    _HAT = 0.5 * np.array([[1.0, 1.0, -1.0], [1.0, -1.0, 1.0], [-1.0, 1.0, 1.0]])
    _OWN_A, _OWN_B = np.array([0, 0, 1]), np.array([1, 2, 2])  # instance 0: pairs 0, 1; 1: 0, 2; 2: 1, 2

    def _blend(self, rows: np.ndarray, dt: float) -> np.ndarray:
        self._n += 1
        a_off = max(dt / self._offset_window_s, 1.0 / self._n)
        a_var = max(dt / self._noise_window_s, 1.0 / self._n)
        self._offset += a_off * ((rows - rows[0]) - self._offset)
        aligned = rows - self._offset
        if len(self.types) != 3:  # two instances: the hat cannot tell them apart, they weigh equally
            return aligned.mean(axis=0)
        d = aligned[self._P0] - aligned[self._P1]
        v = self._pair_var
        v += a_var * (d * d - v)
        var = self._HAT @ v
        # Each σ² lies below its quieter pair's variance; beside one loud sensor the hat's σ² of the quiet two is
        # a small difference of large running variances, noisy and often negative, so none is taken below half
        # that pair's (as if the partner were as quiet): no instance gets all the weight on noise.
        pair_min = np.minimum(v[self._OWN_A], v[self._OWN_B])
        inv = 1.0 / (np.clip(var, 0.5 * pair_min, pair_min) + 1e-18)
        self.weights = inv / inv.sum(axis=0)
        return (self.weights * aligned).sum(axis=0)
