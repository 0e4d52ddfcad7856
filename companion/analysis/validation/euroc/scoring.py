"""A run against the Vicon truth: RMS errors, heading NEES and the Monte Carlo ANEES."""

from __future__ import annotations

import numpy as np

from companion.nav.metrics import anees_bounds, rms

from .data import CHI2_1_95, SCORE_AFTER_S
from .run import RunResult


# -- scoring, figures, command --------------------------------------------------------------------------
def summarize(r: RunResult, after_s: float = SCORE_AFTER_S) -> dict[str, float | int | str]:
    w = r.t >= after_s
    nees = r.heading_nees[w]
    out: dict[str, float | int | str] = {
        "name": r.name,
        "scored_from_s": after_s,
        "scored_to_s": float(r.t[-1]),
        "epochs": int(w.sum()),
        "heading_rms_deg": rms(r.err[w, 2]),
        "heading_max_deg": float(np.max(np.abs(r.err[w, 2]))) if w.any() else float("nan"),
        "roll_rms_deg": rms(r.err[w, 0]),
        "pitch_rms_deg": rms(r.err[w, 1]),
        "velocity_rms_mps": rms(np.linalg.norm(r.err[w, 3:6], axis=1)),
        "position_rms_m": rms(np.linalg.norm(r.err[w, 6:9], axis=1)),
        "heading_sd_median_deg": float(np.median(r.sd[w, 2])) if w.any() else float("nan"),
        "heading_nees_mean": float(np.mean(nees)) if w.any() else float("nan"),
        "heading_nees_frac_below_chi2_95": float(np.mean(nees <= CHI2_1_95)) if w.any() else float("nan"),
        "runtime_s": r.runtime_s,
    }
    if r.bias_gyro_err is not None and w.any():
        out["gyro_bias_err_rms_rps"] = [rms(r.bias_gyro_err[w, i]) for i in range(3)]  # type: ignore[assignment]
    if r.counters:
        out["counters"] = r.counters  # type: ignore[assignment]
    return out


def monte_carlo_anees(results: list[RunResult], after_s: float = SCORE_AFTER_S) -> dict[str, float | list[float]]:
    """Heading ANEES over runs at each epoch, averaged over t ≥ after_s, with the 95% χ² bounds of the mean."""
    n = min(len(r.t) for r in results)
    t = results[0].t[:n]
    nees = np.mean([r.heading_nees[:n] for r in results], axis=0)
    m = len(results)
    lo, hi = anees_bounds(m, 1)
    w = t >= after_s
    return {
        "runs": m,
        "heading_anees": float(np.mean(nees[w])),
        "heading_anees_bounds_95": [float(lo), float(hi)],
        "heading_anees_frac_in_bounds": float(np.mean((nees[w] >= lo) & (nees[w] <= hi))),
        "heading_rms_deg_per_run": [rms(r.err[r.t >= after_s, 2]) for r in results],
        "window_s": [after_s, float(t[-1])],
    }
