"""One look for every figure an operator reads (replay --plot, the run report): colours with one meaning each,
titles that name the log, y-limits that a reset cannot swamp. Matplotlib's object API only (no pyplot state), so
figures can be made from any thread and never open a window."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

# Components of a vector: N/E/D, x/y/z and roll/pitch/yaw share one set of colours; no other artist uses them.
COMPONENT = ("#1f77b4", "#2ca02c", "#9467bd")
ESTIMATE = COMPONENT[0]
BAND_ALPHA = 0.2
FUSED = "#4d4d4d"  # measurements the filter took
REJECTED = "#d62728"  # measurements a gate or a check refused (red: nothing else is red)
GATE = "#000000"
RESET = "#ff7f0e"  # filter resets and GPS outages: events, not values
GPS_FIX = "#17becf"
DEGRADED_COLOR = "#d62728"
FONT = 8


def figure(nrows: int, ncols: int, *, size: tuple[float, float], title: str, degraded: str | None = None,
           sharex: bool = False):  # fmt: skip
    """A figure with its axes grid (always 2-D) and a title that names the log; DEGRADED in red under it."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    fig.suptitle(title if not degraded else f"{title}\n", fontsize=10)
    if degraded:
        fig.text(0.5, 1.0, f"\nDEGRADED: {degraded}", ha="center", va="top", fontsize=10, color=DEGRADED_COLOR,
                 fontweight="bold")  # fmt: skip
    return fig, axes


def legend(ax, **kw) -> None:
    ax.legend(fontsize=FONT - 1, loc=kw.pop("loc", "upper right"), **kw)


def robust_ylim(ax, value: np.ndarray, lo: np.ndarray | None = None, hi: np.ndarray | None = None) -> None:
    """Limits that show every value and the band where it is typical: a band that balloons for a moment (after a
    reset, or while converging) runs off the panel instead of flattening the curve; the reset is marked instead."""
    v = value[np.isfinite(value)]
    if not len(v):
        return
    a, b = float(v.min()), float(v.max())
    if lo is not None and hi is not None:
        half = (hi - lo) / 2
        half = half[np.isfinite(half)]
        if len(half):  # the band's typical width around the whole curve: its spikes are left off the panel
            w = float(np.median(half))
            a, b = a - w, b + w
    pad = 0.05 * (b - a) if b > a else max(abs(a) * 0.05, 1e-6)
    ax.set_ylim(a - pad, b + pad)


def mark_resets(ax, times: Sequence[float], label: str = "filter reset", ls: str = "--") -> None:
    """A vertical line at each reset, one legend entry for them all."""
    for i, t in enumerate(times):
        ax.axvline(t, color=RESET, lw=0.8, ls=ls, label=label if i == 0 else "_nolegend_")


def save(fig, path: Path, dpi: int = 100) -> Path:
    fig.savefig(path, dpi=dpi)
    return path
