"""The validation's figures (matplotlib, PNG)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.nav.metrics import angle_diff

from .inputs import HEADING_MAX_YAW_RATE_RPS, HEADING_MIN_SPEED_MPS, DriveInputs, ned_from
from .run import Track
from .scoring import Errors


# -- plots, table, command ----------------------------------------------------------------------------------
def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _shade_outages(ax: Any, inp: DriveInputs) -> None:
    for k, o in enumerate(inp.outages):
        ax.axvspan(o.start_s, o.end_s, color="0.85", lw=0, label="GPS outage" if k == 0 else None)


def write_plots(out: Path, inp: DriveInputs, tracks: list[Track], errors: list[Errors]) -> list[Path]:
    """map.png, position_error.png, velocity_error.png, heading.png, outage_errors.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"ours": "tab:blue", "pyins": "tab:orange"}
    paths = []
    ref = inp.reference
    lat0, lon0, h0 = float(ref.lat_rad[0]), float(ref.lon_rad[0]), float(ref.alt_m[0])
    ref_ned = ned_from(ref.lat_rad, ref.lon_rad, ref.alt_m, lat0, lon0, h0)

    fig, ax = plt.subplots(figsize=(8, 8))
    ax.plot(ref_ned[:, 1], ref_ned[:, 0], color="k", lw=0.8, label="RTK (reference)")
    for tr in tracks:
        ned = ned_from(tr.lat_rad, tr.lon_rad, tr.alt_m, lat0, lon0, h0)
        for k, o in enumerate(inp.outages):
            s = (tr.t_s > o.start_s) & (tr.t_s <= o.end_s)
            mine = tr.name == "ours"
            ax.plot(ned[s, 1], ned[s, 0], color=colours.get(tr.name), lw=1.5, ls="-" if mine else "--",
                    zorder=3 if mine else 2, label=f"{tr.name}, dead reckoning" if k == 0 else None)  # fmt: skip
    fx = np.array([[f.lat_rad, f.lon_rad, f.alt_m] for f in inp.fixes])
    fned = ned_from(fx[:, 0], fx[:, 1], fx[:, 2], lat0, lon0, h0)
    ax.plot(fned[:, 1], fned[:, 0], ".", ms=2, color="0.5", label="degraded 1 Hz fixes")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("car drive: RTK path and the 15 s GPS outages")
    paths.append(_save(fig, out / "map.png"))

    fig, axes = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    for tr, e in zip(tracks, errors, strict=True):
        c = colours.get(tr.name)
        axes[0].plot(e.t_s, np.hypot(e.pos_n_m[:, 0], e.pos_n_m[:, 1]), color=c, lw=0.8, label=tr.name)
        axes[0].plot(e.t_s, 3 * np.hypot(e.sd_pos_n_m[:, 0], e.sd_pos_n_m[:, 1]), color=c, lw=0.6, ls="--",
                     label=f"{tr.name} 3σ")  # fmt: skip
        axes[1].plot(e.t_s, e.pos_n_m[:, 2], color=c, lw=0.8, label=tr.name)
        axes[1].plot(e.t_s, 3 * e.sd_pos_n_m[:, 2], color=c, lw=0.6, ls="--")
        axes[1].plot(e.t_s, -3 * e.sd_pos_n_m[:, 2], color=c, lw=0.6, ls="--")
    for ax in axes:
        _shade_outages(ax, inp)
    axes[0].set_ylabel("horizontal error [m]")
    axes[1].set_ylabel("down error [m]")
    axes[1].set_xlabel("time from the first RTK epoch [s]")
    axes[0].set_ylim(0, None)
    axes[0].legend(loc="upper left", fontsize=8, ncol=3)
    axes[0].set_title("antenna position minus RTK (degraded 1 Hz GPS, 15 s outages)")
    paths.append(_save(fig, out / "position_error.png"))

    fig, axes = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    for tr, e in zip(tracks, errors, strict=True):
        for i, ax in enumerate(axes):
            ax.plot(e.t_s, e.vel_n_mps[:, i], color=colours.get(tr.name), lw=0.7, label=tr.name)
    for i, ax in enumerate(axes):
        _shade_outages(ax, inp)
        ax.set_ylabel(["north", "east", "down"][i] + " [m/s]")
    axes[0].legend(loc="upper left", fontsize=8)
    axes[0].set_title("velocity minus RTK velocity")
    axes[2].set_xlabel("time from the first RTK epoch [s]")
    paths.append(_save(fig, out / "velocity_error.png"))

    fig, axes = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    for tr, e in zip(tracks, errors, strict=True):
        c = colours.get(tr.name)
        ok = (e.speed_mps > HEADING_MIN_SPEED_MPS) & (np.abs(e.yaw_rate_rps) < HEADING_MAX_YAW_RATE_RPS)
        d = np.degrees(angle_diff(e.yaw_rad, e.cog_rad))
        axes[0].plot(e.t_s[ok], d[ok], ".", ms=2, color=c, label=f"{tr.name}: heading − course over ground")
        axes[0].plot(e.t_s, 3 * np.degrees(e.sd_yaw_rad), color=c, lw=0.7, ls="--", label=f"{tr.name} ±3σ heading")
        axes[0].plot(e.t_s, -3 * np.degrees(e.sd_yaw_rad), color=c, lw=0.7, ls="--")
        axes[1].semilogy(e.t_s, np.degrees(e.sd_yaw_rad), color=c, lw=0.8, label=tr.name)
    for ax in axes:
        _shade_outages(ax, inp)
    axes[0].set_ylabel("[deg]")
    axes[0].set_ylim(-10, 10)
    axes[0].legend(loc="upper left", fontsize=8, ncol=2)
    axes[0].set_title(
        f"heading consistency (points: speed > {HEADING_MIN_SPEED_MPS:.0f} m/s, "
        f"|yaw rate| < {math.degrees(HEADING_MAX_YAW_RATE_RPS):.0f} deg/s)"
    )
    axes[1].set_ylabel("heading σ [deg]")
    axes[1].set_xlabel("time from the first RTK epoch [s]")
    axes[1].legend(loc="upper right", fontsize=8)
    paths.append(_save(fig, out / "heading.png"))

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    width = 0.8 / max(len(tracks), 1)
    for k, (tr, e) in enumerate(zip(tracks, errors, strict=True)):
        vals_h, vals_v = [], []
        for o in inp.outages:
            i = int(np.searchsorted(e.t_s, o.end_s + 1e-6, side="right") - 1)
            ok = i >= 0 and e.t_s[i] > o.start_s
            vals_h.append(math.hypot(*e.pos_n_m[i, :2]) if ok else np.nan)
            vals_v.append(abs(e.pos_n_m[i, 2]) if ok else np.nan)
        x = np.arange(len(inp.outages)) + (k - (len(tracks) - 1) / 2) * width
        axes[0].bar(x, vals_h, width, color=colours.get(tr.name), label=tr.name)
        axes[1].bar(x, vals_v, width, color=colours.get(tr.name), label=tr.name)
    labels = [f"{o.start_s:.0f} s" for o in inp.outages]
    for ax, what in zip(axes, ("horizontal", "vertical"), strict=True):
        ax.set_xticks(np.arange(len(labels)), labels, fontsize=8)
        ax.set_ylabel(f"{what} error at the outage end [m]")
        ax.set_xlabel("outage start")
        ax.legend(fontsize=8)
    paths.append(_save(fig, out / "outage_errors.png"))
    return paths
