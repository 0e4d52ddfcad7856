"""The validation's figures (matplotlib, PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.analysis.validation.error_grid import save_error_grid

from .data import CHI2_1_95, SCORE_AFTER_S, Array
from .run import RunResult
from .scoring import summarize


def plot_run(r: RunResult, path: Path) -> None:
    """Errors against the Vicon truth with the filter's ±3σ (attitude, velocity, position)."""
    groups = [
        ("attitude error [deg]", [0, 1, 2], ["roll", "pitch", "heading"]),
        ("velocity error [m/s]", [3, 4, 5], ["north", "east", "down"]),
        ("position error [m]", [6, 7, 8], ["north", "east", "down"]),
    ]
    s = summarize(r)
    title = (f"EuRoC V1_01, real IMU: {r.name} — heading RMS after {SCORE_AFTER_S:.0f} s {s['heading_rms_deg']:.2f}°, "
             f"roll {s['roll_rms_deg']:.2f}°, pitch {s['pitch_rms_deg']:.2f}°")  # fmt: skip
    save_error_grid(path, r.t, r.err, r.sd, groups, title, lw=0.9, mark_s=SCORE_AFTER_S)


def plot_nees(r: RunResult, path: Path, mc: dict | None, mc_nees: tuple[Array, Array] | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    ax.semilogy(r.t, np.maximum(r.heading_nees, 1e-6), lw=0.7, color="tab:red", label=f"{r.name}: heading NEES")
    ax.axhline(CHI2_1_95, color="tab:red", ls="--", lw=0.8, label="χ²₁ 95%")
    if mc is not None and mc_nees is not None:
        t, nees = mc_nees
        lo, hi = mc["heading_anees_bounds_95"]
        ax.semilogy(t, nees, lw=1.0, color="tab:blue", label=f"ANEES over {mc['runs']} runs")
        ax.axhspan(lo, hi, color="tab:blue", alpha=0.15, label="ANEES 95% bounds")
    ax.axvline(SCORE_AFTER_S, color="grey", lw=0.5, ls=":")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("NEES")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
