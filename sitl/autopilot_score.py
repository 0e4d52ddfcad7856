"""The mock autopilot's score: the estimates that came back against its truth (sitl/score.py's pure functions),
what it received and sent, its faults' windows, the camera's summary."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.nav import earth

from . import score as sc

if TYPE_CHECKING:
    from .autopilot import MockAutopilot

ESTIMATES = ("ATTITUDE", "VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ODOMETRY")  # what comes back
SOURCE = {"VSE": "VISION_SPEED_ESTIMATE", "ODO": "ODOMETRY"}
# The score's camera entry without a camera (the keys of sitl.camera_stream.CameraStream.summary).
CAMERA_OFF = {"mode": "off", "key": None, "rate_hz": None, "published": 0, "skipped_before_reboot": 0,
              "render_ms": None, "dark_frames": 0, "dropped_session_down": 0}  # fmt: skip

def score_flight(ap: MockAutopilot) -> dict[str, Any]:
    """Errors of the estimates over sim time ≥ score_after, counts, rates and latency (see the CLI help)."""
    dur, after = ap.truth.traj.duration_s, ap.score_after_s

    def with_truth(rows: Sequence[tuple[float, ...]], width: int) -> tuple[np.ndarray, Any]:
        a = np.array(rows, float).reshape(-1, width)
        a = a[(a[:, 0] >= 0.0) & (a[:, 0] <= dur)]
        return a, (ap.truth.state(a[:, 0]) if len(a) else None)

    att, st = with_truth(ap.att, 4)
    err = sc.attitude_errors_deg(att[:, 1:], st.euler_rad) if st is not None else np.zeros((0, 3))
    pos, sp = with_truth(ap.pos, 7)
    pos_rms, pos_h = None, np.zeros(0)
    if sp is not None:
        ned = earth.geodetic_to_ned(sp.lat_rad, sp.lon_rad, sp.alt_m, pos[:, 4], pos[:, 5], pos[:, 6])  # type: ignore[arg-type]
        pos_rms = sc.norm_rms(pos[:, 0], pos[:, 1:4], np.asarray(ned).T, after)
        pos_h = np.hypot(pos[:, 1] - ned[0], pos[:, 2] - ned[1])
    vel, sv = with_truth(ap.vel["VSE"] or ap.vel["ODO"], 4)
    vel_rms = sc.norm_rms(vel[:, 0], vel[:, 1:4], sv.vel_n_mps, after) if sv is not None else None
    vel_e = np.linalg.norm(vel[:, 1:4] - sv.vel_n_mps, axis=1) if sv is not None else np.zeros(0)
    wall = (ap.wall_end or time.monotonic()) - ap.wall0  # streaming only, without the final drain
    o, faults = ap.origin_e7, ap.faults
    origin = {"lat_e7": o[0], "lon_e7": o[1], "alt_mm": o[2], "set_by_companion": o != ap.start_e7}
    fl = [{"kind": f.fault.kind, "start_s": f.fault.start_s, "duration_s": f.fault.duration_s, "injected": f.count}
          for f in faults]  # fmt: skip
    bounds = dict(sc.RECOVERY_BOUNDS)
    if ap.camera is None:
        bounds["yaw_deg"] = None  # heading is not observable without vision
    series = {"roll": (att[:, 0], err[:, 0]), "pitch": (att[:, 0], err[:, 1]), "yaw": (att[:, 0], err[:, 2]),
              "pos_h": (pos[:, 0], pos_h), "vel": (vel[:, 0], vel_e)}  # fmt: skip
    ap.error_series = series  # for --trace
    return {
        "scenario": ap.scenario.name,
        "seed": ap.seed,
        "duration_s": ap.now,
        "score_after_s": after,
        "wall_s": wall,
        "speedup": ap.now / wall if wall > 0 else None,
        "attitude": sc.attitude_summary(att[:, 0], err, after),
        "velocity_rms_mps": vel_rms,
        "velocity_source": SOURCE["VSE" if ap.vel["VSE"] else "ODO"] if vel_rms is not None else None,
        "position_rms_m": pos_rms,
        "received": dict(ap.received),
        "rates_hz": sc.rates_hz(ap.rx_times, after, ap.now),
        "latency_ms": sc.latency_summary(ap.lat_ms),
        "heartbeat_max_gap_s": sc.max_gap_s(ap.rx_times.get("HEARTBEAT", []), after, ap.now),
        "estimates": sum(ap.received.get(k, 0) for k in ESTIMATES),
        "rx_bad_frames": ap.rx_bad,
        "sent": dict(ap.w.sent),
        "imu": {"message": ap.imu_name, "rate_hz": ap.imu_rate_hz / ap.imu_k if ap.imu_k else 0.0},
        "origin": origin,
        "faults": fl,
        "fault_windows": sc.fault_windows(fl, min(ap.now, dur), series, bounds),
        "recovery_bounds": bounds,
        "fault_log": ap.fault_log,
        "statustext": ap.statustexts,
        "camera": ap.camera.summary() if ap.camera is not None else dict(CAMERA_OFF),
    }
