"""Scoring of the companion's estimates against truth: pure functions on arrays (sim-time seconds, SI units)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

Arr = NDArray[np.float64]


def wrap_deg(a: ArrayLike) -> Arr:
    """Angles [deg] wrapped to [−180, 180)."""
    return (np.asarray(a, float) + 180.0) % 360.0 - 180.0


def attitude_errors_deg(est_rad: ArrayLike, truth_rad: ArrayLike) -> Arr:
    """(N, 3) roll, pitch, yaw errors [deg], estimate − truth, each wrapped (yaw crosses ±180° in turns)."""
    return wrap_deg(np.degrees(np.asarray(est_rad, float) - np.asarray(truth_rad, float)))


def rms(x: ArrayLike) -> float | None:
    """Root mean square, None when there is nothing to average (JSON null rather than NaN)."""
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x**2))) if x.size else None


def in_window(t: ArrayLike, after_s: float, end_s: float = math.inf) -> NDArray[np.bool_]:
    t = np.asarray(t, float)
    return (t >= after_s) & (t <= end_s)


def attitude_summary(t: ArrayLike, err_deg: ArrayLike, after_s: float) -> dict[str, float | int | None]:
    """RMS per axis and max |yaw| over t ≥ after."""
    e = np.asarray(err_deg, float).reshape(-1, 3)[in_window(t, after_s)]
    return {
        "roll_rms_deg": rms(e[:, 0]),
        "pitch_rms_deg": rms(e[:, 1]),
        "yaw_rms_deg": rms(e[:, 2]),
        "yaw_abs_max_deg": float(np.max(np.abs(e[:, 2]))) if len(e) else None,
        "n": len(e),
    }


def norm_rms(t: ArrayLike, est: ArrayLike, truth: ArrayLike, after_s: float) -> float | None:
    """RMS of the norm of the (N, 3) error over t ≥ after."""
    d = (np.asarray(est, float) - np.asarray(truth, float)).reshape(-1, 3)[in_window(t, after_s)]
    return rms(np.linalg.norm(d, axis=1))


def rates_hz(times: Mapping[str, Sequence[float]], after_s: float, end_s: float) -> dict[str, float | None]:
    """Messages per sim second of each name over [after, end]."""
    span = end_s - after_s
    if span <= 0:
        return dict.fromkeys(times)
    return {k: float(np.count_nonzero(in_window(v, after_s, end_s))) / span for k, v in times.items()}


def latency_summary(ms: Sequence[float]) -> dict[str, float | int | None]:
    a = np.asarray(ms, float)
    if not a.size:
        return {"median": None, "p99": None, "n": 0}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def boot_to_sim(t_boot_s: float, now_sim_s: float, jump_s: float | None) -> float:
    """Sim time of an autopilot boot time; after a reboot at sim ``jump_s`` (boot = sim − jump from then on) a boot
    time below jump_s is ambiguous, and the candidate nearer to now wins (estimates describe the recent past)."""
    if jump_s is None:
        return t_boot_s
    after = t_boot_s + jump_s
    if t_boot_s >= jump_s:
        return after
    return after if abs(after - now_sim_s) <= abs(t_boot_s - now_sim_s) else t_boot_s
