"""`companion replay --plot DIR` (and the run report): figures that explain themselves — every axis labelled with
its unit, a legend for every colour and band, the log's name in every title, DEGRADED marked (style:
:mod:`companion.analysis.plot_style`)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from companion.analysis import plot_style as ps
from companion.nav.rotation import wrap_pi

AXES_NED = ("north", "east", "down")
# Innovation units per aid source: GPS in NED; vision on the normalized image plane (the translation direction).
INNOVATION = {
    "gps_pos": (AXES_NED, "m"),
    "gps_vel": (AXES_NED, "m/s"),
    "vision": (("u", "v"), "normalized image plane, 1"),
}
T_LABEL = "sensor time [s]"


def _title(log_name: str, what: str) -> str:
    return f"{log_name}: {what}" if log_name else what


def reset_times(t: np.ndarray, E) -> list[float]:
    """Sensor times of the filter resets: where an estimate's reset counter moves on."""
    rc = np.array([e.reset_counter for e in E])
    return [float(x) for x in t[1:][np.diff(rc) != 0]]


def gate_resets(statuses, source: str) -> list[float]:
    """Sensor times at which a fix of ``source`` was fused after its gate timed out (the measured states were
    released to a wide σ first: the band balloons there)."""
    return [s.time_s for s in statuses if s.source == source and s.reason == "fused_reset"]


GATE_RESET_LABEL = "reset to a fix after a gate timeout"


def state_figure(t, E, log_name: str = "", degraded: str | None = None, statuses=()):
    """Attitude (yaw unwrapped), velocity, gyro and accelerometer bias, each with its ±3σ band from the filter
    covariance; y-limits robust to the band's spikes, resets marked."""

    def arr(f):
        return np.array([f(e) for e in E])

    att = np.degrees(arr(lambda e: e.euler_rad))
    att[:, 2] = np.degrees(np.unwrap(arr(lambda e: e.euler_rad[2])))  # no ±180° jumps drawn as vertical lines
    groups = [
        ("attitude", "deg", att, arr(lambda e: np.degrees(e.sd_euler_rad)),
         ["roll", "pitch", "yaw (unwrapped)"]),
        ("velocity", "m/s", arr(lambda e: e.vel_n_mps), arr(lambda e: e.sd_vel_n_mps), list(AXES_NED)),
        ("gyro bias", "deg/s", arr(lambda e: np.degrees(e.bias_gyro_rps)),
         arr(lambda e: np.degrees(e.sd_bias_gyro_rps)), ["x", "y", "z"]),
        ("accelerometer bias", "m/s²", arr(lambda e: e.bias_accel_mps2), arr(lambda e: e.sd_bias_accel_mps2),
         ["x", "y", "z"]),
    ]  # fmt: skip
    resets = reset_times(np.asarray(t), E)
    fig, axes = ps.figure(len(groups), 3, size=(14, 11), sharex=True, degraded=degraded,
                          title=_title(log_name, "estimated state with its ±3σ band (filter covariance)"))  # fmt: skip
    for row, (name, unit, val, sd, labels) in enumerate(groups):
        for k in range(3):
            ax = axes[row, k]
            v = val[:, k]
            c = ps.COMPONENT[k]
            ax.plot(t, v, lw=0.8, color=c, label="estimate")
            lo, hi = v - 3 * sd[:, k], v + 3 * sd[:, k]
            ax.fill_between(t, lo, hi, color=c, alpha=ps.BAND_ALPHA, lw=0, label="±3σ")
            ps.robust_ylim(ax, v, lo, hi)
            ps.mark_resets(ax, resets)
            if name == "velocity":
                ps.mark_resets(ax, gate_resets(statuses, "gps_vel"), GATE_RESET_LABEL, ":")
            ax.set_title(f"{name} {labels[k]}", fontsize=9)
            ax.set_ylabel(f"{name} [{unit}]", fontsize=ps.FONT)
            ps.legend(ax)
    for ax in axes[-1]:
        ax.set_xlabel(T_LABEL)
    return fig, axes


def position_figure(t, E, log_name: str = "", degraded: str | None = None, statuses=()):
    from companion.nav import earth

    e0 = E[0]
    ned = np.array([earth.ned_offset(e.lat_rad, e.lon_rad, e.alt_m, e0.lat_rad, e0.lon_rad, e0.alt_m) for e in E])
    sdp = np.array([e.sd_pos_n_m for e in E])
    resets = reset_times(np.asarray(t), E)
    fig, axes = ps.figure(1, 3, size=(14, 4), degraded=degraded,
                          title=_title(log_name, "position from the first estimate, with its ±3σ band"))  # fmt: skip
    for k, name in enumerate(AXES_NED):
        ax = axes[0, k]
        c = ps.COMPONENT[k]
        lo, hi = ned[:, k] - 3 * sdp[:, k], ned[:, k] + 3 * sdp[:, k]
        ax.plot(t, ned[:, k], lw=0.8, color=c, label="estimate")
        ax.fill_between(t, lo, hi, color=c, alpha=ps.BAND_ALPHA, lw=0, label="±3σ")
        ps.robust_ylim(ax, ned[:, k], lo, hi)
        ps.mark_resets(ax, resets)
        ps.mark_resets(ax, gate_resets(statuses, "gps_pos"), GATE_RESET_LABEL, ":")
        ax.set_title(f"position {name}", fontsize=9)
        ax.set_ylabel(f"{name} [m]", fontsize=ps.FONT)
        ax.set_xlabel(T_LABEL)
        ps.legend(ax)
    return fig, axes, ned


def gps_outages(times: np.ndarray, t_end: float, min_gap_s: float = 3.0) -> list[tuple[float, float]]:
    """Spans without any GPS fix longer than ``min_gap_s`` (or three typical intervals), the end of the log
    included."""
    if len(times) < 2:
        return []
    gap = max(min_gap_s, 3 * float(np.median(np.diff(times))))
    spans = [(float(a), float(b)) for a, b in itertools.pairwise(times) if b - a > gap]
    if t_end - times[-1] > gap:
        spans.append((float(times[-1]), float(t_end)))
    return spans


def track_figure(t, E, ned, statuses, log_name: str = "", degraded: str | None = None):
    """North–east track of the estimate with the GPS fixes (the estimate at the fix time plus the position
    innovation: where the receiver put it, the lever arm aside), gated fixes and outages marked."""
    fig, axes = ps.figure(1, 1, size=(8, 8), degraded=degraded,
                          title=_title(log_name, "north–east track and GPS fixes"))  # fmt: skip
    ax = axes[0, 0]
    t = np.asarray(t)
    ax.plot(ned[:, 1], ned[:, 0], lw=0.8, color=ps.ESTIMATE, label="estimate")
    ax.plot(ned[:1, 1], ned[:1, 0], "o", color=ps.ESTIMATE, ms=6, mfc="none", label="start")
    gps = [s for s in statuses if s.source == "gps_pos"]
    with_inn = [s for s in gps if len(s.innovation) >= 2 and np.all(np.isfinite(s.innovation[:2]))]
    if with_inn:
        ts = np.array([s.time_s for s in with_inn])
        pred = np.column_stack([np.interp(ts, t, ned[:, k]) for k in (0, 1)])
        fix = pred + np.array([s.innovation[:2] for s in with_inn])
        fused = np.array([s.fused for s in with_inn])
        if fused.any():
            ax.plot(fix[fused, 1], fix[fused, 0], ".", ms=3, color=ps.GPS_FIX, label="GPS fix, fused")
        if (~fused).any():
            ax.plot(fix[~fused, 1], fix[~fused, 0], "x", ms=5, color=ps.REJECTED, label="GPS fix, gated")
    outages = gps_outages(np.array(sorted(s.time_s for s in gps)), float(t[-1]))
    for i, (a, b) in enumerate(outages):
        m = (t >= a) & (t <= b)
        ax.plot(ned[m, 1], ned[m, 0], lw=2.5, color=ps.RESET, alpha=0.8,
                label="GPS outage (no fix > 3 s)" if i == 0 else "_nolegend_")  # fmt: skip
    ax.set_xlabel("east of the first estimate [m]")
    ax.set_ylabel("north of the first estimate [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ps.legend(ax, loc="best")
    return fig, axes, outages


def innovations_figure(statuses, log_name: str = "", degraded: str | None = None):
    """Per aid source: the innovation components (left) and the test ratio against its gate (right)."""
    sources = [s for s in INNOVATION if any(x.source == s and len(x.innovation) for x in statuses)]
    if not sources:
        return None, None
    fig, axes = ps.figure(len(sources), 2, size=(14, 3.2 * len(sources)), degraded=degraded,
                          title=_title(log_name, "aid-source innovations and test ratios"))  # fmt: skip
    for i, src in enumerate(sources):
        ss = [s for s in statuses if s.source == src and len(s.innovation)]
        ts = np.array([s.time_s for s in ss])
        names, unit = INNOVATION[src]
        dim = min(len(names), max(len(s.innovation) for s in ss))
        inn = np.array([np.pad(s.innovation[:dim], (0, dim - len(s.innovation[:dim])), constant_values=np.nan)
                        for s in ss])  # fmt: skip
        ax = axes[i, 0]
        for k in range(dim):
            ax.plot(ts, inn[:, k], ".", ms=2, color=ps.COMPONENT[k], label=names[k])
        ax.set_title(f"{src} innovation (measured − predicted)", fontsize=9)
        ax.set_ylabel(f"innovation [{unit}]", fontsize=ps.FONT)
        ax.set_xlabel(T_LABEL)
        ps.robust_ylim(ax, np.percentile(inn[np.isfinite(inn)], [0.5, 99.5]) if np.isfinite(inn).any() else inn)
        ps.legend(ax, markerscale=4)
        ax = axes[i, 1]
        fused = np.array([s.fused for s in ss])
        tr = np.array([s.test_ratio for s in ss])
        ok = np.isfinite(tr) & (tr > 0)
        if (fused & ok).any():
            ax.semilogy(ts[fused & ok], tr[fused & ok], ".", ms=2, color=ps.FUSED, label="fused")
        if (~fused & ok).any():
            ax.semilogy(ts[~fused & ok], tr[~fused & ok], "x", ms=3, color=ps.REJECTED, label="rejected")
        ax.set_yscale("log")
        ax.axhline(1.0, color=ps.GATE, lw=0.8, label="gate (test ratio 1)")
        ax.set_title(f"{src} test ratio", fontsize=9)
        ax.set_ylabel("NIS / gate [1]", fontsize=ps.FONT)
        ax.set_xlabel(T_LABEL)
        ps.legend(ax, markerscale=3)
    return fig, axes


def reference_figure(t, E, reference: dict, compare_after: float, log_name: str = "", degraded: str | None = None):
    """Our attitude minus each of the log's references (wrapped difference), and where the comparison starts."""
    fig, axes = ps.figure(3, 1, size=(12, 8), sharex=True, degraded=degraded,
                          title=_title(log_name, "attitude difference to the log's reference"))  # fmt: skip
    axes = axes[:, 0]
    eul = np.unwrap(np.array([e.euler_rad for e in E]), axis=0)
    colors = ("#1f77b4", "#8c564b", "#e377c2", "#7f7f7f")
    drawn = False
    for j, (name, ref) in enumerate(reference.items()):
        r = np.array(ref, dtype=float)
        r = r[np.isfinite(r[:, 0]) & (r[:, 0] >= t[0]) & (r[:, 0] <= t[-1])]
        if not len(r):
            continue
        drawn = True
        for k in range(3):
            d = np.degrees(wrap_pi(np.interp(r[:, 0], t, eul[:, k]) - r[:, k + 1]))
            axes[k].plot(r[:, 0], d, lw=0.8, color=colors[j % len(colors)], label=f"ours − {name}")
    if not drawn:
        return None, None
    for k, axis in enumerate(("roll", "pitch", "yaw")):
        axes[k].set_ylabel(f"{axis} difference [deg]")
        axes[k].axvline(t[0] + compare_after, color="k", lw=0.5, ls="--", label="start of the comparison")
        ps.legend(axes[k])
    axes[-1].set_xlabel(f"{T_LABEL} (dashed: start of the convergence-excluded comparison)")
    return fig, axes


def figures(res, compare_after: float = 60.0, log_name: str = "", degraded: str | None = None) -> dict:
    """Every figure of a replay, by file stem (matplotlib Figure objects; the caller saves them)."""
    if not res.estimates:
        return {}
    t = np.array([x for x, _ in res.estimates])
    E = [e for _, e in res.estimates]
    out = {"state": state_figure(t, E, log_name, degraded, res.statuses)[0]}
    fig, _, ned = position_figure(t, E, log_name, degraded, res.statuses)
    out["position"] = fig
    out["track"] = track_figure(t, E, ned, res.statuses, log_name, degraded)[0]
    fig, _ = innovations_figure(res.statuses, log_name, degraded)
    if fig is not None:
        out["innovations"] = fig
    if res.reference:
        fig, _ = reference_figure(t, E, res.reference, compare_after, log_name, degraded)
        if fig is not None:
            out["reference_difference"] = fig
    return out


def plot_all(res, out: Path, compare_after: float = 60.0, log_name: str = "",
             degraded: str | None = None) -> list[Path]:  # fmt: skip
    """Writes every figure of :func:`figures` as PNG into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    return [ps.save(fig, out / f"{name}.png") for name, fig in figures(res, compare_after, log_name, degraded).items()]
