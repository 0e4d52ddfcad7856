"""The allowed values of every numeric service setting: unit, range, finiteness, and for the camera rotation its
orthonormality. The one table read by the TOML loader (companion/onboard/config.py), the MAVLink parameter protocol and
``params.json`` (companion/onboard/params.py), so that no path can set a value another refuses.

A key's type and shape are those of its dataclass field (checked by the loader's coercion); this table adds what
the type cannot say. Every int, float, tuple and array field of :class:`~companion.onboard.config.ServiceConfig` has an
entry (tests/test_config_schema.py holds the table to that).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

Number = int | float
PI = math.pi


@dataclass(frozen=True)
class Spec:
    """``lo`` ≤ value ≤ ``hi`` (strictly on an open end), finite; for tuples and arrays, each element. ``rotation``:
    a 3×3 rotation matrix (orthonormal to 1e-6, determinant +1)."""

    lo: Number
    hi: Number
    unit: str = ""
    lo_open: bool = False
    hi_open: bool = False
    rotation: bool = False

    def interval(self) -> str:
        lo, hi = _show(self.lo), _show(self.hi)
        text = f"{'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"
        return f"{text} {self.unit}" if self.unit else text

    def _scalar_problem(self, v: Any) -> str | None:
        if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
            return "must be a number"
        if isinstance(v, float | np.floating) and not math.isfinite(v):
            return f"must be a finite number (got {_show(v)})"
        # int against float compares exactly in Python, so an integer of 400 digits is refused, not converted
        low = v <= self.lo if self.lo_open else v < self.lo
        high = v >= self.hi if self.hi_open else v > self.hi
        if low or high:
            return f"must be in {self.interval()} (got {_show(v)})"
        return None

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is not allowed ("must be ..."), or None."""
        if isinstance(value, np.ndarray | tuple | list):
            arr = np.asarray(value, dtype=float) if not isinstance(value, np.ndarray) else value
            if not np.all(np.isfinite(arr)):
                return f"must be finite numbers (got {np.asarray(arr).tolist()})"
            for x in np.ravel(arr).tolist():
                why = self._scalar_problem(x)
                if why is not None:
                    return f"must have every element in {self.interval()} (got {_show(x)})"
            if self.rotation:
                C = np.asarray(arr, dtype=float)
                if C.shape != (3, 3) or not (np.allclose(C @ C.T, np.eye(3), atol=1e-6) and np.linalg.det(C) > 0):
                    return "must be a rotation matrix (orthonormal, determinant +1)"
            return None
        return self._scalar_problem(value)


def _show(v: Any) -> str:
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int | np.integer):
        v = int(v)
        # str() of a huge integer is slow and refused beyond 4300 digits; its size is what matters here
        return str(v) if abs(v) < 10**15 else f"an integer of about {int(v.bit_length() * math.log10(2)) + 1} digits"
    return f"{float(v):g}"


def _pos(hi: Number, unit: str) -> Spec:
    """(0, hi]: a rate, a duration or a σ that must not be zero."""
    return Spec(0, hi, unit, lo_open=True)


INT32_MAX = 2**31 - 1
LEVER_ARM = Spec(-100.0, 100.0, "m")
SIGMA_PROB = Spec(0.9, 0.999999, "probability")

# Dotted ServiceConfig key → its Spec. Ranges of the MAVLink parameters (companion/onboard/params.py) are these.
SCHEMA: dict[str, Spec] = {
    "link.baud": Spec(1, INT32_MAX, "bit/s"),
    "link.udp_rcvbuf_bytes": Spec(0, INT32_MAX, "bytes"),  # and 0 or ≥ 4096 (companion/onboard/config.py)
    "imu.instance": Spec(0, 255, "index"),  # RAW_IMU.id / HIGHRES_IMU.id are uint8
    "imu.rate_hz": Spec(10.0, 1000.0, "Hz"),
    "imu.min_rate_hz": Spec(0.0, 1000.0, "Hz"),
    "imu.timeout_s": _pos(3600.0, "s"),
    "gps.rate_hz": Spec(1.0, 20.0, "Hz"),
    "gps.epoch_delay_s": Spec(0.0, 0.5, "s"),
    "gps.delay_s": Spec(0.0, 0.5, "s"),
    "outputs.attitude_hz": Spec(1.0, 200.0, "Hz"),
    "outputs.vision_position_hz": Spec(1.0, 50.0, "Hz"),
    "outputs.heartbeat_hz": _pos(10.0, "Hz"),
    "outputs.component_id": Spec(1, 255, "id"),
    "outputs.max_heading_sd_deg": Spec(0.0, 180.0, "deg"),
    "filter.imu.gyro_noise_rps_per_sqrt_hz": Spec(1e-5, 0.1, "rad/s/√Hz"),
    "filter.imu.accel_noise_mps2_per_sqrt_hz": Spec(1e-5, 1.0, "m/s²/√Hz"),
    "filter.imu.gyro_bias_rw_rps_per_sqrt_s": Spec(0.0, 1e-3, "rad/s/√s"),
    "filter.imu.accel_bias_rw_mps2_per_sqrt_s": Spec(0.0, 1e-2, "m/s²/√s"),
    "filter.init.pos_ne_m": Spec(0.0, 1e5, "m"),
    "filter.init.pos_d_m": Spec(0.0, 1e5, "m"),
    "filter.init.vel_mps": Spec(0.0, 1e3, "m/s"),
    "filter.init.roll_pitch_rad": Spec(0.0, PI, "rad"),
    "filter.init.yaw_rad": Spec(0.0, PI, "rad"),
    "filter.init.gyro_bias_rps": Spec(0.0, 1.0, "rad/s"),
    "filter.init.accel_bias_mps2": Spec(0.0, 10.0, "m/s²"),
    "filter.init.vel_d_unmeasured_mps": Spec(0.0, 100.0, "m/s"),
    "filter.init.min_speed_mps": Spec(0.0, 100.0, "m/s"),
    "filter.init.from_fix_sigma_scale": _pos(100.0, ""),
    "filter.init.levelled_roll_pitch_rad": Spec(0.0, PI, "rad"),
    "filter.heading.unknown_sd_rad": _pos(2.0 * PI, "rad"),
    "filter.heading.vision_min_sd_rad": Spec(0.0, PI, "rad"),
    "filter.heading.prior_sd_rad": _pos(PI, "rad"),
    "filter.heading.gsf.models": Spec(2, 64, "models"),
    "filter.heading.gsf.accel_noise_mps2_per_sqrt_hz": _pos(100.0, "m/s²/√Hz"),
    "filter.heading.gsf.gyro_noise_rps_per_sqrt_hz": _pos(10.0, "rad/s/√Hz"),
    "filter.heading.gsf.min_sigma_vel_mps": _pos(100.0, "m/s"),
    "filter.heading.gsf.step_s": _pos(1.0, "s"),
    "filter.heading.gsf.innovation_clip": _pos(100.0, "σ"),
    "filter.heading.gsf.min_weight": Spec(0.0, 0.1, ""),
    "filter.heading.gsf.accept_sd_rad": _pos(PI, "rad"),
    "filter.gps.lever_arm_b_m": LEVER_ARM,
    "filter.gps.sigma_pos_ne_m": _pos(1e4, "m"),
    "filter.gps.sigma_pos_d_m": _pos(1e4, "m"),
    "filter.gps.sigma_vel_mps": _pos(1e3, "m/s"),
    "filter.gps.min_sigma_pos_m": _pos(1e3, "m"),
    "filter.gps.min_sigma_vel_mps": _pos(100.0, "m/s"),
    "filter.gps.gate_prob": SIGMA_PROB,
    "filter.gps.max_delay_s": Spec(0.0, 10.0, "s"),
    "filter.gps.gate_timeout_s": Spec(0.0, 3600.0, "s"),
    "filter.gps.time_sd_s": Spec(0.0, 1.0, "s"),
    "filter.vision.C_b_c": Spec(-1.0, 1.0, "", rotation=True),
    "filter.vision.lever_arm_b_m": LEVER_ARM,
    "filter.vision.min_tracks": Spec(2, 100_000, "tracks"),
    "filter.vision.min_inliers": Spec(2, 500, "tracks"),
    "filter.vision.window_length": Spec(1, 64, "clones"),
    "filter.vision.min_baseline_m": Spec(0.0, 1e4, "m"),
    "filter.vision.target_baseline_m": Spec(0.0, 1e4, "m"),
    "filter.vision.max_baseline_m": Spec(0.0, 1e4, "m"),
    "filter.vision.max_interval_s": _pos(3600.0, "s"),
    "filter.vision.max_off_axis_deg": Spec(0.0, 90.0, "deg"),
    "filter.vision.min_parallax": Spec(0.0, 1.0, ""),
    "filter.vision.max_direction_sd_deg": Spec(0.0, 90.0, "deg", lo_open=True),
    "filter.vision.min_flow_sigmas": Spec(0.0, 1e3, "σ"),
    "filter.vision.ransac_iters": Spec(1, 10_000, "iterations"),
    "filter.vision.inlier_chi2": _pos(1e4, ""),
    "filter.vision.gate_prob": SIGMA_PROB,
    "filter.vision.iterations": Spec(1, 100, "iterations"),
    "filter.vision.sigma_scale": Spec(0.1, 100.0, ""),
    "filter.vision.max_delay_s": Spec(0.0, 10.0, "s"),
    "filter.vision.gate_timeout_s": Spec(0.0, 3600.0, "s"),
    "filter.cov_interval_s": _pos(10.0, "s"),
    "filter.max_imu_gap_s": _pos(60.0, "s"),  # and longer than one IMU period (companion/onboard/config.py)
    "fleet.estimate_hz": _pos(20.0, "Hz"),
    "fleet.health_hz": _pos(20.0, "Hz"),
    "recording.max_file_mb": _pos(1e6, "MiB"),
    "recording.max_file_s": _pos(1e7, "s"),
    "recording.budget_mb": _pos(1e9, "MiB"),
    "recording.flush_interval_s": _pos(3600.0, "s"),
    "recording.foxglove_port": Spec(0, 65535, "TCP port"),  # 0: off
    "gcs.baud": Spec(1, INT32_MAX, "bit/s"),
    "gcs.max_queue_kb": _pos(1e6, "KiB"),
    "gcs.peer_timeout_s": _pos(1e6, "s"),
    "gcs.max_bytes_per_s": Spec(0.0, 1e9, "B/s"),  # 0: no limit
    "gcs.attitude_hz": Spec(0.0, 1000.0, "Hz"),  # 0: not sent there
    "gcs.estimate_hz": Spec(0.0, 1000.0, "Hz"),
    "gcs.heartbeat_hz": Spec(0.0, 100.0, "Hz"),
    "diagnostics.named_value_hz": Spec(0.0, 10.0, "Hz"),
    "diagnostics.vision_lost_s": _pos(3600.0, "s"),
    "max_track_age_s": _pos(3600.0, "s"),
    "max_tracks": Spec(1, 100_000, "tracks"),
    "request_interval_s": _pos(3600.0, "s"),
    "summary_interval_s": _pos(86400.0, "s"),
}


def problem(key: str, value: Any) -> str | None:
    """Why ``value`` is not allowed for the dotted ``key`` ("'key' must be ..."), or None. A key without an entry
    is only required to be finite when it is a number."""
    spec = SCHEMA.get(key)
    if spec is None:
        if isinstance(value, float) and not math.isfinite(value):
            return f"{key!r} must be a finite number (got {value})"
        return None
    why = spec.problem(value)
    return None if why is None else f"{key!r} {why}"
