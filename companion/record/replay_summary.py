"""What `companion replay` writes of a replay: the estimates as CSV (docs/design.md §5), the summary lines and the
attitude difference from the log's own reference."""

from __future__ import annotations

import csv
import logging
import math
from collections import Counter
from pathlib import Path

import numpy as np

from companion.nav.metrics import angle_diff, max_abs, rms
from companion.record.replay_logs import Rate, ReplayResult


class HeldWarnings(logging.Handler):
    """The service's warnings during a replay, held back and printed after it: a refusal stays one line, and the
    progress bar is not broken up."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(f"{record.levelname.lower()}: {record.getMessage()}")


CSV_COLUMNS = [
    "time_s", "lat_deg", "lon_deg", "alt_m", "vn_mps", "ve_mps", "vd_mps", "roll_deg", "pitch_deg", "yaw_deg",
    "sd_roll_deg", "sd_pitch_deg", "sd_yaw_deg", "sd_n_m", "sd_e_m", "sd_d_m", "sd_vn_mps", "sd_ve_mps", "sd_vd_mps",
    "bgx_rps", "bgy_rps", "bgz_rps", "bax_mps2", "bay_mps2", "baz_mps2",
    "sd_bgx_rps", "sd_bgy_rps", "sd_bgz_rps", "sd_bax_mps2", "sd_bay_mps2", "sd_baz_mps2",
]  # fmt: skip
# docs/design.md §5: these first, exactly so; the others follow them.
DESIGN_CSV_COLUMNS = CSV_COLUMNS[:13]


def write_csv(path: Path, res: ReplayResult) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for t, e in res.estimates:
            r, p, y = np.degrees(e.euler_rad)
            sr, sp, sy = np.degrees(e.sd_euler_rad)
            w.writerow(
                [f"{t:.6f}", f"{math.degrees(e.lat_rad):.9f}", f"{math.degrees(e.lon_rad):.9f}", f"{e.alt_m:.3f}",
                 *(f"{v:.4f}" for v in e.vel_n_mps), f"{r:.4f}", f"{p:.4f}", f"{y:.4f}", f"{sr:.4f}", f"{sp:.4f}",
                 f"{sy:.4f}", *(f"{v:.3f}" for v in e.sd_pos_n_m), *(f"{v:.4f}" for v in e.sd_vel_n_mps),
                 *(f"{v:.3e}" for v in e.bias_gyro_rps), *(f"{v:.3e}" for v in e.bias_accel_mps2),
                 *(f"{v:.3e}" for v in e.sd_bias_gyro_rps), *(f"{v:.3e}" for v in e.sd_bias_accel_mps2)]
            )  # fmt: skip


def reference_difference(
    res: ReplayResult, name: str, after_s: float, until_s: float = math.inf
) -> dict[str, float] | None:
    """Our attitude minus a reference (interpolated at the reference times), RMS and max [deg], from ``after_s``
    after the first estimate with a known heading (a tilt-only estimate's yaw is a placeholder) to ``until_s`` of
    sensor time."""
    ref = res.reference.get(name)
    known = [(t, e) for t, e in res.estimates if e.heading_known]
    if not ref or not known:
        return None
    te = np.array([t for t, _ in known])
    eul = np.array([e.euler_rad for _, e in known])
    r = np.array(ref, dtype=float)
    r = r[np.isfinite(r[:, 0]) & (r[:, 0] >= te[0] + after_s) & (r[:, 0] <= min(te[-1], until_s))]
    if len(r) == 0:
        return None
    out = {}
    for k, axis in enumerate(("roll", "pitch", "yaw")):
        d = np.degrees(angle_diff(np.interp(r[:, 0], te, np.unwrap(eul[:, k])), r[:, k + 1]))
        out[f"{axis}_rms_deg"] = rms(d)
        out[f"{axis}_max_deg"] = max_abs(d)
        out[f"{axis}_mean_deg"] = float(np.mean(d))
    out["n"] = len(r)
    return out


def hz_text(r: Rate) -> str:
    return f"{r.hz:.1f} Hz" if math.isfinite(r.hz) else "no rate"


def listing(counts: Counter, keep, top: int = 8) -> str:
    """'NAME count, ...' of the most frequent names that ``keep`` accepts (and how many more there are)."""
    items = [(k, n) for k, n in counts.most_common() if keep(k) and k != "BAD_DATA"]
    text = ", ".join(f"{k} {n:,}" for k, n in items[:top])
    return text + (f" and {len(items) - top} more types" if len(items) > top else "")


NOT_A_VERDICT = ("keyframe", "waiting_baseline")  # vision's pairing steps: neither fused nor rejected


def aid_counts(counters: Counter, sources: tuple[str, ...]) -> dict[str, tuple[int, int, int]]:
    """Per aid source: (fused, gated, rejected) measurements, from the navigator's ``<source>.<reason>`` counters;
    fused includes ``fused_reset``, rejected is every other verdict that is not fused (gated included)."""
    out = {}
    for src in sources:
        fused = counters[f"{src}.fused"] + counters[f"{src}.fused_reset"]
        rejected = sum(v for k, v in counters.items() if k.partition(".")[0] == src
                       and k.partition(".")[2] not in ("fused", "fused_reset", *NOT_A_VERDICT))  # fmt: skip
        out[src] = (fused, counters[f"{src}.gated"], rejected)
    return out


def summary_lines(res: ReplayResult, path: Path) -> list[str]:
    svc = res.service
    nav = svc.nav
    dur = res.imu.span_s
    tracks = svc.counters["tracks.received"]
    blend = f"; {', '.join(res.imu_blend)} blended" if res.imu_blend else ""
    lines = [
        f"{path.name} ({res.kind}): {dur:.1f} s of sensor time replayed in {res.wall_s:.1f} s "
        f"({res.imu_samples / max(res.wall_s, 1e-9):,.0f} IMU samples/s)",
        f"  IMU {res.imu.n} samples ({hz_text(res.imu)}{blend}), GPS {res.gps.n} messages ({hz_text(res.gps)}; "
        f"{nav.counters['gps.received']} fixes to the filter), tracks {tracks} frames"
        f"{f' ({tracks / dur:.1f} Hz mean)' if tracks and dur > 0 else ''}, {len(res.estimates)} estimates, "
        f"resets {nav.reset_counter}",
    ]
    rej: dict[str, Counter] = {}
    for k, v in nav.counters.items():
        src, _, reason = k.partition(".")
        if src in ("gps_pos", "gps_vel", "vision") and reason not in ("fused", *NOT_A_VERDICT):
            rej.setdefault(src, Counter())[reason] += v
    for src in ("gps_pos", "gps_vel", "vision"):
        fused = nav.counters[f"{src}.fused"]
        why = ", ".join(f"{r} {n}" for r, n in rej.get(src, Counter()).most_common()) or "none rejected"
        lines.append(f"  {src}: fused {fused}; {why}")
    words = ("malformed", "incomplete", "duplicate", "out_of_order", "absurd", "no_3d_fix", "gap", "bad_data",
             "bad_crc")
    dropped = {k: v for k, v in {**svc.counters, **nav.counters}.items() if any(w in k for w in words)}
    dropped |= {f"log.{k}": v for k, v in res.bad.items() if v}
    if dropped:
        lines.append("  dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(dropped.items())))
    lines.append(heading_line(res))
    if res.estimates:
        e = res.estimates[-1][1]
        sd = np.degrees(e.sd_euler_rad)
        lines.append(
            f"  final σ: roll {sd[0]:.2f}° pitch {sd[1]:.2f}° yaw {sd[2]:.2f}°, "
            f"position {np.linalg.norm(e.sd_pos_n_m):.2f} m, velocity {np.linalg.norm(e.sd_vel_n_mps):.3f} m/s, "
            f"gyro bias {np.degrees(np.linalg.norm(e.sd_bias_gyro_rps)) * 3600:.1f}°/h, "
            f"accelerometer bias {np.linalg.norm(e.sd_bias_accel_mps2) * 1e3:.1f} mm/s²"
        )
    return lines


def heading_line(res: ReplayResult) -> str:
    """Where the heading came from, and how long the estimates were tilt only (roll, pitch, velocity and position
    good; the heading a placeholder, VISION_POSITION_ESTIMATE held) and why, from the sources' own counters."""
    nav = res.service.nav
    tilt_only = [t for t, e in res.estimates if not e.heading_known]
    hd = nav.heading
    if not res.estimates:
        return "  heading: no estimates (no 3D GPS fix with velocity)"
    if hd.known and not tilt_only:
        return f"  heading: {hd.source}, σ {math.degrees(hd.sd_rad):.2f}° at the end"
    span = f"{len(tilt_only)} estimates tilt only ({tilt_only[-1] - tilt_only[0]:.1f} s from t = {tilt_only[0]:.1f} s)"
    if hd.known:
        return f"  heading: {hd.source} at t = {hd.since_s:.1f} s, σ {math.degrees(hd.sd_rad):.2f}° at the end; {span}"
    h, c = nav.cfg.heading, nav.counters
    why = []
    if not h.from_vision:
        why.append("vision pairs off (filter.heading.from_vision)")
    elif res.service.counters["tracks.received"] == 0:
        why.append("no camera tracks")
    else:
        why.append(f"no vision pair solved ({c['vision.keyframe']} keyframes, {c['vision.low_baseline']} too short)")
    if not h.gsf.enabled:
        why.append("yaw estimator off")
    elif nav.gsf.started:
        why.append(
            f"yaw estimator σ {math.degrees(nav.gsf.sd_rad):.0f}° (needs < {math.degrees(h.gsf.accept_sd_rad):.0f}°: "
            "a horizontal manoeuvre)"
        )
    why.append("ATTITUDE prior off" if not h.from_prior else "no ATTITUDE yaw")
    if h.from_course:
        why.append(f"first fix slower than {nav.cfg.init.min_speed_mps:g} m/s (course)")
    return f"  heading: unknown, {span}: " + "; ".join(why)
