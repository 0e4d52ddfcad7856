"""Scoring an ArduPilot SITL flight from what its ground station heard (:class:`sitl.ardupilot_link.Recorder`):
attitude errors against SIMSTATE truth over the flight's window, the hovers, the receiver's latency, the
companion's VISION_POSITION_ESTIMATE spacing and restart, what the autopilot said; pure functions."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from . import score
from .ardupilot_link import Recorder
from .ardupilot_mission import NAV_LAND, NAV_LOITER_TIME


def truth_arrays(rec: Recorder) -> tuple[np.ndarray, np.ndarray]:
    """(t, euler) of the SIMSTATE truth, t strictly increasing (repeats of one stamp dropped)."""
    a = np.array([r[:4] for r in rec.truth], float).reshape(-1, 4)
    keep = np.concatenate([[True], np.diff(a[:, 0]) > 0]) if len(a) else np.zeros(0, bool)
    return a[keep, 0], a[keep, 1:4]


def truth_track(rec: Recorder) -> tuple[np.ndarray, np.ndarray]:
    """(t, [lat, lon] in degrees) of the SIMSTATE truth, t strictly increasing (repeats of one stamp dropped)."""
    t = np.array([r[0] for r in rec.truth], float)
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    return t[keep], np.array([r[4:6] for r in rec.truth], float).reshape(-1, 2)[keep]


def score_attitude(rec: Recorder, which: str, after_s: float, end_s: float = math.inf) -> dict[str, Any]:
    """Roll/pitch/yaw RMS and max |yaw| of ``which`` ("autopilot" or "companion") vs truth over [after, end]."""
    rows = rec.autopilot_att if which == "autopilot" else rec.companion_att
    est = np.array(rows, float).reshape(-1, 4)
    t_tr, e_tr = truth_arrays(rec)
    if not len(t_tr):
        est = est[:0]
    est = est[(est[:, 0] >= max(after_s, t_tr[0] if len(t_tr) else 0.0)) & (est[:, 0] <= min(end_s, t_tr[-1]))]
    truth = score.interp_euler(t_tr, e_tr, est[:, 0]) if len(est) else np.zeros((0, 3))
    err = score.attitude_errors_deg(est[:, 1:4], truth)
    out = score.attitude_summary(est[:, 0], err, after_s)
    out["roll_pitch_abs_max_deg"] = float(np.max(np.abs(err[:, :2]))) if len(err) else None
    return out


def flight_window(rec: Recorder, vehicle: str, after_arm_s: float = 60.0) -> tuple[float, float]:
    """The scored window [arm + after_arm_s, end]: the end is the start of the landing (the mission reaching its
    NAV_LAND item) for a plane (its flare and roll-out are not the cruise we compare), touch-down for a copter."""
    t_arm = next((t for t, _, armed in rec.modes if armed), math.nan)
    land_seq = rec.mission_cmds.index(NAV_LAND) if NAV_LAND in rec.mission_cmds else math.inf
    t_land = next((t for t, q in rec.mission_seq if q >= land_seq), rec.t_boot_s)
    if vehicle == "copter":
        t_land = next((t for t, h in rec.relative_alt_m if t > t_land and h < 0.5), rec.t_boot_s)
    return t_arm + after_arm_s, t_land


def _segments(rec: Recorder, cmd: int) -> list[tuple[float, float]]:
    """Boot-time spans during which the mission's current item had command ``cmd``."""
    out, seq = [], [*rec.mission_seq, (rec.t_boot_s, -1)]
    for (t0, q), (t1, _) in itertools.pairwise(seq):
        if 0 <= q < len(rec.mission_cmds) and rec.mission_cmds[q] == cmd:
            out.append((t0, t1))
    return out


def gps_stamp_lag_s(rec: Recorder, min_speed_mps: float = 10.0) -> float | None:
    """How long before its GPS_RAW_INT stamp the SITL's receiver measured its position [s], the median over the
    fixes faster than ``min_speed_mps``: the time at which the SIMSTATE track (interpolated on a 1 ms grid) comes
    closest to each fix, within 0.5 s before to 0.2 s after its stamp. None without such fixes."""
    t_tr, tr = truth_track(rec)
    fixes = [g for g in rec.gps if g[3] >= min_speed_mps and len(t_tr) and t_tr[0] + 0.5 <= g[0] <= t_tr[-1]]
    if not fixes:
        return None
    k_e = math.cos(math.radians(float(tr[0, 0])))
    lags = []
    for t, lat, lon, _ in fixes:
        grid = np.arange(t - 0.5, min(t + 0.2, t_tr[-1]), 0.001)
        dn = np.interp(grid, t_tr, tr[:, 0]) - lat
        de = (np.interp(grid, t_tr, tr[:, 1]) - lon) * k_e
        lags.append(t - grid[int(np.argmin(dn * dn + de * de))])
    return float(np.median(lags))


def horizontal_motion_s(rec: Recorder, after_s: float, min_speed_mps: float = 2.0) -> float | None:
    """The first boot time after ``after_s`` at which the SIMSTATE track's horizontal speed (over 1 s) exceeds
    ``min_speed_mps``: where a heading without compass or camera becomes observable (the yaw estimator needs
    horizontal acceleration). None if it never does."""
    t_tr, ll_deg = truth_track(rec)
    ll = np.radians(ll_deg)
    if len(t_tr) < 2:
        return None
    n_m = (ll[:, 0] - ll[0, 0]) * 6378137.0
    e_m = (ll[:, 1] - ll[0, 1]) * 6378137.0 * math.cos(ll[0, 0])
    later = np.interp(t_tr + 1.0, t_tr, n_m), np.interp(t_tr + 1.0, t_tr, e_m)
    fast = (np.hypot(later[0] - n_m, later[1] - e_m) > min_speed_mps) & (t_tr > after_s) & (t_tr + 1.0 <= t_tr[-1])
    return float(t_tr[np.argmax(fast)]) if fast.any() else None


def vpe_spacing_ms(rec: Recorder) -> float | None:
    """The smallest interval between the companion's VISION_POSITION_ESTIMATE stamps [ms] (EKF3 drops samples
    < 20 ms apart), within each reset_counter."""
    gaps = []
    for rc in {r for _, _, r in rec.vpe}:
        us = np.sort([u for _, u, r in rec.vpe if r == rc])
        gaps += np.diff(us).tolist()
    return 1e3 * min(gaps) if gaps else None


def _vpe_back_s(rec: Recorder) -> float | None:
    """From the restart to the first VISION_POSITION_ESTIMATE of the new process (a new reset_counter) [s]."""
    if rec.restart_s is None:
        return None
    old = {r for t, _, r in rec.vpe if t <= rec.restart_s}
    return next((t - rec.restart_s for t, _, r in rec.vpe if t > rec.restart_s and r not in old), None)


def summarize(rec: Recorder, vehicle: str, after_arm_s: float = 60.0) -> dict[str, Any]:
    """EKF3's and the companion's attitude errors over :func:`flight_window`, and what the autopilot said."""
    lo, hi = flight_window(rec, vehicle, after_arm_s)
    bad = ("bad ahrs", "ext nav", "failsafe", "lane switch", "switched to", "yaw reset", "emergency", "visodom")
    t_arm = next((t for t, _, armed in rec.modes if armed), math.nan)
    t_air = next((t for t, h in rec.relative_alt_m if t > t_arm and h > 1.0), None)
    t_active = next((t for t, st, _ in rec.companion_heartbeat if st == 4), None)
    t_motion = None if t_air is None else horizontal_motion_s(rec, t_air)
    t_usable = math.inf if t_active is None else t_active
    hover = [score_attitude(rec, "companion", max(a, t_usable), b) for a, b in _segments(rec, NAV_LOITER_TIME)]
    return {
        "window_s": [lo, hi],
        "autopilot": score_attitude(rec, "autopilot", lo, hi),
        "companion": score_attitude(rec, "companion", lo, hi),
        "autopilot_texts": [f"{t:.1f} {s}" for t, s in rec.statustext if any(b in s.lower() for b in bad)],
        "yaw_aligned_s": [t for t, s in rec.statustext if "yaw aligned" in s.lower()],  # EKF3's own alignment
        "armed_s": t_arm,
        "airborne_s": t_air,
        "companion_active_s": t_active,
        "heading_after_takeoff_s": None if t_air is None or t_active is None else t_active - t_air,
        "heading_after_motion_s": None if t_motion is None or t_active is None else t_active - t_motion,
        "hover": hover,
        "first_vpe_s": rec.vpe[0][0] if rec.vpe else None,
        "vpe_min_spacing_ms": vpe_spacing_ms(rec),
        "gps_stamp_lag_s": gps_stamp_lag_s(rec),
        "vpe_reset_counters": sorted({r for _, _, r in rec.vpe}),
        "restart_s": rec.restart_s,
        "vpe_back_after_restart_s": _vpe_back_s(rec),
        "timesync": rec.timesync,
        "landed": bool(rec.modes and not rec.modes[-1][2]),
    }


def comparison_table(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    """A Markdown table of (label, attitude summary) rows: roll, pitch, yaw RMS and max |yaw| [deg]."""
    def f(x: float | None) -> str:
        return "–" if x is None else f"{x:.2f}°"

    out = ["| | roll RMS | pitch RMS | yaw RMS | yaw max |", "|---|---|---|---|---|"]
    for label, a in rows:
        out.append(f"| {label} | {f(a['roll_rms_deg'])} | {f(a['pitch_rms_deg'])} | {f(a['yaw_rms_deg'])} "
                   f"| {f(a['yaw_abs_max_deg'])} |")  # fmt: skip
    return "\n".join(out)
