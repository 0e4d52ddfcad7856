"""Whether a replay was of any use: the checks after a log's replay, and the one line that says what the log has
instead of what the filter needs (the refusals of `companion replay`, exit status 2)."""

from __future__ import annotations

import math
from pathlib import Path

from companion.onboard.config import ServiceConfig
from companion.record.replay_logs import ReplayError, ReplayResult
from companion.record.replay_summary import listing


def check_usable(
    path: Path, res: ReplayResult, cfg: ServiceConfig, imu_instance: int | None, allow_slow_imu: bool
) -> None:
    """Raises :class:`ReplayError` (one line: what the log has instead) when the replay of ``path`` is no use: no
    input, no IMU of the one asked for, an IMU too slow for the filter (unless allowed), no usable GPS."""
    cut = f"; the log is also {res.truncated}" if res.truncated else ""
    if not res.inputs:
        what = "no MAVLink input recorded in it" if res.kind == "mcap" else "nothing decodable in its "
        what += "" if res.kind == "mcap" else f"{path.stat().st_size:,} bytes"
        name = imu_name(res.kind, res, cfg, imu_instance)
        raise ReplayError(f"{path}: no {name} messages: {what}{cut if res.kind == 'mcap' else ''}")
    if res.imu.n == 0:
        raise ReplayError(f"{path}: {no_imu(res, cfg, imu_instance)}{cut}")
    rate, need = res.imu.hz, cfg.imu.min_rate_hz
    if not rate >= need and not allow_slow_imu:
        what = imu_name(res.kind, res, cfg, imu_instance)
        got = f"{rate:.1f} Hz" if math.isfinite(rate) else "no measurable rate"
        raise ReplayError(
            f"{path}: IMU ({what}) at {got} ({res.imu.n} samples over {res.imu.span_s:.1f} s), below the "
            f"{need:.0f} Hz the filter needs; refused (--allow-slow-imu runs it anyway, labelled degraded){cut}"
        )
    svc = res.service
    if svc.nav.counters["gps.received"] == 0:
        if res.gps.n:
            c = svc.counters + svc.nav.counters
            reasons = ", ".join(f"{k[4:]} {v}" for k, v in sorted(c.items()) if k.startswith("gps.") and v)
            why = f"{res.gps.n} GPS messages, none usable ({reasons})"
        else:
            like = listing(res.inputs, lambda k: "GPS" in k.upper() or "GLOBAL_POSITION" in k.upper()) or "none"
            gps = {"bin": "GPS", "ulog": "vehicle_gps_position or sensor_gps"}.get(res.kind, "GPS_RAW_INT")
            why = f"no {gps} messages (GPS-like ones found: {like})"
        raise ReplayError(f"{path}: {why}; {res.imu.n} IMU samples, nothing to align with{cut}")


def no_imu(res: ReplayResult, cfg: ServiceConfig, imu_instance: int | None) -> str:
    """What the log has instead of the IMU asked for: IMU-like messages, the other instances, the rest."""
    want = imu_name(res.kind, res, cfg, imu_instance)
    inst = ""
    if res.imu_other_instances:
        ids = ", ".join(f"id {i}: {n}" for i, n in sorted(res.imu_other_instances.items()))
        mine = (imu_instance or 0) if res.kind in ("bin", "ulog") else cfg.imu.instance
        inst = f" of instance {mine} ({want} of other instances: {ids})"
    like = listing(res.inputs, lambda k: "IMU" in k) or "none"
    other = listing(res.inputs, lambda k: "IMU" not in k, 6)
    if res.kind == "ulog":
        return f"no {want} data{inst}; topics read: {listing(res.inputs, lambda k: True) or 'none'}"
    hint = "--imu-instance N" if res.kind == "bin" else "--imu-message NAME (imu.instance: the instance)"
    return (
        f"no {want} messages{inst}; IMU-like ones found: {like}; other messages: {other} "
        f"({res.inputs.total():,} in all); {hint} picks another IMU"
    )


def imu_name(kind: str, res: ReplayResult | None, cfg: ServiceConfig, imu_instance: int | None) -> str:
    """The IMU the replay of a ``kind`` log takes, as the user names it."""
    if kind == "bin":
        return f"IMU{'' if not imu_instance else imu_instance + 1}"
    if kind == "ulog":
        return "sensor_combined or vehicle_imu"
    svc = res.service if res is not None else None
    return svc.ingest.message if svc is not None else cfg.imu.message
