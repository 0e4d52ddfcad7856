"""Scoring of the companion's estimates against truth: pure functions on arrays (sim-time seconds, SI units)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.nav import metrics
from companion.nav.metrics import wrap_deg

Arr = NDArray[np.float64]


def attitude_errors_deg(est_rad: ArrayLike, truth_rad: ArrayLike) -> Arr:
    """(N, 3) roll, pitch, yaw errors [deg], estimate − truth, each wrapped (yaw crosses ±180° in turns)."""
    return wrap_deg(np.degrees(np.asarray(est_rad, float) - np.asarray(truth_rad, float)))


def interp_euler(t: ArrayLike, euler_rad: ArrayLike, t_query: ArrayLike) -> Arr:
    """(N, 3) roll, pitch, yaw [rad] of a truth series (t increasing) linearly interpolated at ``t_query``; yaw is
    unwrapped first, so that a query between −179° and 179° lands near ±180°, not near 0°."""
    e = np.asarray(euler_rad, float).reshape(-1, 3)
    tq = np.asarray(t_query, float)
    u = np.column_stack([e[:, 0], e[:, 1], np.unwrap(e[:, 2])])
    return np.column_stack([np.interp(tq, np.asarray(t, float), u[:, k]) for k in range(3)])


def rms(x: ArrayLike) -> float | None:
    """Root mean square, None when there is nothing to average (JSON null rather than NaN)."""
    return metrics.rms(x) if np.size(x) else None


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


def max_gap_s(times: Sequence[float], after_s: float, end_s: float) -> float | None:
    """The longest silence of one message over [after, end] (sim time), its ends included; None if never heard."""
    t = np.asarray([x for x in times if after_s <= x <= end_s], float)
    if not t.size:
        return None
    return float(np.max(np.diff(np.concatenate([[after_s], t, [end_s]]))))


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


# Recovery bounds after a fault (paper scenario, docs/design.md §4 sensors): an estimate is "recovered" once every error
# stays inside these until the next fault (or the end of the flight). Yaw is bounded only with vision, since
# without it heading is not observable in straight flight (the paper's negative result, ≈ 8° off).
RECOVERY_BOUNDS = {"roll_pitch_deg": 1.0, "yaw_deg": 2.0, "pos_h_m": 5.0, "vel_mps": 0.5}
_SETTLED_S = 1.0  # a recovery needs at least this much of the window inside the bounds after it


def _window_stats(t: Arr, e: Arr, lo: float, hi: float) -> tuple[float | None, float | None]:
    """(RMS, max |e|) of the samples with lo ≤ t ≤ hi, or (None, None)."""
    sel = in_window(t, lo, hi)
    return (rms(e[sel]), float(np.max(np.abs(e[sel])))) if np.any(sel) else (None, None)


def fault_windows(
    faults: Sequence[Mapping[str, float]],
    end_s: float,
    series: Mapping[str, tuple[ArrayLike, ArrayLike]],
    bounds: Mapping[str, float | None],
) -> list[dict[str, object]]:
    """Per fault (``start_s``, ``duration_s``): when the estimate recovered and its errors during and after.

    ``series`` maps "roll", "pitch", "yaw" [deg], "pos_h" [m] (horizontal position error norm) and "vel" [m/s] to
    (t, error) arrays in sim time. The fault's *after* window runs from its end to the start of the next later
    fault (or ``end_s``); ``recovered_after_s`` is the time from the fault's end after which every bounded error
    stays inside ``bounds`` (keys of :data:`RECOVERY_BOUNDS`, None = not bounded) for the rest of that window, and
    at least 1 s of it remains (None: not recovered in the window). *During* runs from the fault's start to the
    recovery (to the window's end without one); *after* from the recovery to the window's end.
    """
    ser = {k: (np.asarray(t, float), np.asarray(e, float)) for k, (t, e) in series.items()}
    limit = {"roll": bounds.get("roll_pitch_deg"), "pitch": bounds.get("roll_pitch_deg"), "yaw": bounds.get("yaw_deg"),
             "pos_h": bounds.get("pos_h_m"), "vel": bounds.get("vel_mps")}  # fmt: skip
    starts = sorted({float(f["start_s"]) for f in faults})
    out: list[dict[str, object]] = []
    for f in faults:
        start, end = float(f["start_s"]), float(f["start_s"]) + float(f["duration_s"])
        later = [s for s in starts if s > start]
        w_end = min(later[0] if later else end_s, end_s)
        recovered: float | None = 0.0
        for k, (t, e) in ser.items():
            lim = limit.get(k)
            if lim is None or recovered is None:
                continue
            sel = in_window(t, end, w_end)
            tw, ew = t[sel], e[sel]
            bad = np.flatnonzero(np.abs(ew) > lim)
            if len(tw) == 0 or (len(bad) and bad[-1] == len(tw) - 1):
                recovered = None  # no estimate in the window, or still outside the bound at its end
            elif len(bad):
                recovered = max(recovered, float(tw[bad[-1] + 1]) - end)
        if recovered is not None and end + recovered > w_end - _SETTLED_S:
            recovered = None
        t_rec = w_end if recovered is None else end + recovered
        during, after = {}, {}
        for k, (t, e) in ser.items():
            during[k] = _window_stats(t, e, start, max(t_rec, end))[1]
            after[k] = _window_stats(t, e, t_rec, w_end)[0] if recovered is not None else None
        pos_t, pos_e = ser.get("pos_h", (np.zeros(0), np.zeros(0)))
        before_end = np.flatnonzero(in_window(pos_t, start, end))
        att_t = ser.get("roll", (np.zeros(0), np.zeros(0)))[0]
        att_t = att_t[in_window(att_t, start - 0.1, w_end)]
        out.append({
            "kind": f.get("kind"), "start_s": start, "end_s": end, "window_end_s": w_end,
            "recovered_after_s": recovered,
            "during_max": during,  # max |error| from the start to the recovery
            "after_rms": after,  # RMS from the recovery to the window's end
            "pos_h_at_end_m": float(pos_e[before_end[-1]]) if len(before_end) else None,  # drift at the fault's end
            "estimate_gap_max_s": float(np.max(np.diff(att_t))) if len(att_t) > 1 else None,  # ATTITUDE silence
        })  # fmt: skip
    return out
