"""PX4 ULog (.ulg) topics → core types: the one place their units and time fields are handled.

Every topic's ``timestamp`` is µs since boot (the autopilot clock our outputs are stamped on live).

- ``sensor_combined``: ``gyro_rad[3]`` [rad/s] and ``accelerometer_m_s2[3]`` [m/s²], each the mean over its
  integration interval ``gyro_integral_dt`` / ``accelerometer_integral_dt`` [µs]; ``timestamp`` is the gyro's.
- ``vehicle_imu``: ``delta_angle[3]`` [rad] and ``delta_velocity[3]`` [m/s] over ``delta_angle_dt`` /
  ``delta_velocity_dt`` [µs], ending at ``timestamp_sample``.
- ``vehicle_gps_position`` / ``sensor_gps``: ``lat``/``lon`` [1e-7 deg] and ``alt`` [mm above MSL] (PX4 ≤ 1.13),
  or ``latitude_deg``/``longitude_deg`` [deg] and ``altitude_msl_m`` [m] (1.14 on); ``vel_n_m_s``, ``vel_e_m_s``,
  ``vel_d_m_s`` [m/s, NED] valid when ``vel_ned_valid``; ``fix_type`` ≥ 3 is 3D; ``eph``/``epv`` [m] and
  ``s_variance_m_s`` [m/s] the receiver's accuracies; ``timestamp`` is the driver's publication, the fix is
  ``delay_s`` older (as for DataFlash).
- ``vehicle_attitude``: ``q[4]`` (w, x, y, z), body FRD → NED: PX4's own attitude, a peer.

PX4's integrators have already applied the coning correction to these increments: they are marked
``from_rates`` so that the core does not apply a second one. PX4 removes its calibration offsets (not its EKF bias
estimate) before logging: our bias states estimate the rest.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping

import numpy as np

from companion.adapters.samples import IngestResult, imu_reason
from companion.nav.types import GpsFix, ImuSample

IMU_TOPICS = ("sensor_combined", "vehicle_imu")
GPS_TOPICS = ("vehicle_gps_position", "sensor_gps")
ATTITUDE_TOPIC = "vehicle_attitude"
MAX_DT_S = 0.5  # a longer integration interval is not one sample (a gap): the nominal interval is used

Fields = Mapping[str, np.ndarray]  # one topic's data as pyulog gives it: field name → column


def _vec(d: Fields, name: str) -> np.ndarray:
    return np.column_stack([np.asarray(d[f"{name}[{i}]"], float) for i in range(3)])


def _dt(col: np.ndarray | None, t_s: np.ndarray, nominal_s: float) -> np.ndarray:
    """Integration intervals [s] from a µs column, else from successive sample times; out of (0, MAX_DT_S]:
    the nominal interval (the navigator sees the timestamps and decides about gaps)."""
    if col is not None:
        dt = np.asarray(col, float) * 1e-6
    else:
        dt = np.diff(t_s, prepend=t_s[0] - nominal_s) if len(t_s) else np.zeros(0)
    return np.where((dt > 0.0) & (dt <= MAX_DT_S), dt, nominal_s)


def imu_samples(topic: str, d: Fields, nominal_rate_hz: float = 200.0) -> Iterator[IngestResult]:
    """The rows of an IMU topic as :class:`ImuSample`, in log order, or the reason a row is dropped: the MAVLink
    IMU's gate (:func:`companion.adapters.samples.imu_reason`) on its mean rates. Raises KeyError for a topic
    without the fields needed."""
    nominal = 1.0 / nominal_rate_hz
    if topic == "sensor_combined":
        t = np.asarray(d["timestamp"], float) * 1e-6
        dt = _dt(d.get("gyro_integral_dt"), t, nominal)
        # Mean rates: the accelerometer's over the gyro's interval, so that one sample has one interval
        dtheta = _vec(d, "gyro_rad") * dt[:, None]
        dvel = _vec(d, "accelerometer_m_s2") * dt[:, None]
    elif topic == "vehicle_imu":
        t = np.asarray(d["timestamp_sample"] if "timestamp_sample" in d else d["timestamp"], float) * 1e-6
        dt = _dt(d.get("delta_angle_dt"), t, nominal)
        dt_v = _dt(d.get("delta_velocity_dt"), t, nominal)
        dtheta = _vec(d, "delta_angle")
        # A velocity interval that differs from the angle's: scaled onto it (one sample has one interval)
        dvel = _vec(d, "delta_velocity") * (dt / dt_v)[:, None]
    else:
        raise ValueError(f"not an IMU topic: {topic}")
    gyro, accel = dtheta / dt[:, None], dvel / dt[:, None]

    def row(i: int) -> IngestResult:
        why = imu_reason(float(t[i]), *accel[i].tolist(), *gyro[i].tolist())
        return IngestResult(
            ImuSample(float(t[i]), float(dt[i]), dtheta[i], dvel[i], True) if why == "ok" else None, why
        )

    # The columns are read above, at the call (a missing field raises there); the samples are made as consumed
    return (row(i) for i in range(len(t)))


def _column(d: Fields, *names: str) -> tuple[str, np.ndarray] | None:
    for n in names:
        if n in d:
            return n, np.asarray(d[n], float)
    return None


def gps_fixes(d: Fields, delay_s: float = 0.2) -> Iterator[tuple[float, IngestResult]]:
    """The rows of a GPS topic as (publication time [s], :class:`GpsFix` or why it is dropped: "malformed", or
    "no_3d_fix" as for GPS_RAW_INT), in log order. Raises KeyError / ValueError for a topic without the fields
    needed."""
    pub = np.asarray(d["timestamp"], float) * 1e-6
    lat, lon, alt = (
        _column(d, "latitude_deg", "lat"),
        _column(d, "longitude_deg", "lon"),
        _column(d, "altitude_msl_m", "alt"),
    )
    if lat is None or lon is None or alt is None:
        raise ValueError("GPS topic without lat/lon/alt (or latitude_deg/longitude_deg/altitude_msl_m)")
    deg = 1.0 if lat[0] == "latitude_deg" else 1e-7
    lat_rad, lon_rad = np.radians(lat[1] * deg), np.radians(lon[1] * deg)
    alt_m = alt[1] * (1.0 if alt[0] == "altitude_msl_m" else 1e-3)
    vel = np.column_stack([np.asarray(d.get(f"vel_{a}_m_s", np.full(len(pub), np.nan)), float) for a in "ned"])
    if "vel_ned_valid" in d:
        vel[np.asarray(d["vel_ned_valid"]) == 0] = np.nan
    fix_type = np.asarray(d.get("fix_type", np.zeros(len(pub))), int)
    sats = np.asarray(d.get("satellites_used", np.zeros(len(pub))), int)

    def acc(name: str) -> np.ndarray:
        x = np.asarray(d.get(name, np.zeros(len(pub))), float)
        return np.where(np.isfinite(x) & (x > 0.0), x, np.nan)  # 0 or NaN: the receiver does not say

    eph, epv, sacc = acc("eph"), acc("epv"), acc("s_variance_m_s")

    def opt(x: float) -> float | None:
        return None if math.isnan(x) else float(x)

    def fix(i: int) -> IngestResult:
        if not (math.isfinite(pub[i]) and math.isfinite(lat_rad[i] + lon_rad[i] + alt_m[i])):
            return IngestResult(None, "malformed")
        if fix_type[i] < 3:
            return IngestResult(None, "no_3d_fix")
        return IngestResult(
            GpsFix(
                float(pub[i]) - delay_s,
                float(lat_rad[i]),
                float(lon_rad[i]),
                float(alt_m[i]),
                vel[i].copy(),
                int(fix_type[i]),
                opt(eph[i]),
                opt(epv[i]),
                opt(sacc[i]),
                int(sats[i]),
            ),
            "ok",
        )

    # The columns are read above, at the call (a missing field raises there); the fixes are made as consumed
    return ((float(pub[i]), fix(i)) for i in range(len(pub)))


def attitude_euler(d: Fields) -> list[tuple[float, float, float, float]]:
    """``vehicle_attitude`` rows as (time [s], roll, pitch, yaw [rad]), ZYX Euler angles of body → NED."""
    t = np.asarray(d["timestamp"], float) * 1e-6
    w, x, y, z = (np.asarray(d[f"q[{i}]"], float) for i in range(4))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return [(float(t[i]), float(roll[i]), float(pitch[i]), float(yaw[i])) for i in range(len(t))]
