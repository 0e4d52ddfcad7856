"""Scoring arithmetic shared by the experiments, the validations, the replay and the simulator's score: RMS,
angle differences wrapped to ±π (±180°) and the χ² bounds of an average NEES. Pure functions on arrays."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .rotation import wrap_pi

Arr = NDArray[np.float64]

__all__ = ["anees_bounds", "angle_diff", "max_abs", "rms", "wrap_deg", "wrap_pi"]


def rms(x: ArrayLike) -> float:
    """Root mean square; NaN when there is nothing to average."""
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def max_abs(x: ArrayLike) -> float:
    """Largest magnitude; NaN when empty."""
    x = np.asarray(x, float)
    return float(np.max(np.abs(x))) if x.size else math.nan


def wrap_deg(a: ArrayLike) -> Arr:
    """Angles [deg] wrapped to [−180, 180)."""
    return (np.asarray(a, float) + 180.0) % 360.0 - 180.0


def angle_diff(a: ArrayLike, b: ArrayLike) -> Arr:
    """``a − b`` [rad], wrapped to [−π, π): a heading error that crosses ±π is small, not 2π."""
    return np.asarray(wrap_pi(np.asarray(a, float) - np.asarray(b, float)))


def anees_bounds(n: int, dof: int, quantiles: tuple[float, float] = (0.025, 0.975)) -> list[float]:
    """Bounds (by default the two-sided 95%) of the mean of ``n`` independent NEES values of ``dof`` degrees of
    freedom each: χ² with n·dof degrees of freedom, divided by n. NaN bounds for n = 0."""
    if n <= 0:
        return [math.nan, math.nan]
    from scipy.stats import chi2  # only the analysis asks for these: the flight's and replay's imports stay light

    lo, hi = chi2.ppf(list(quantiles), n * dof) / n
    return [float(lo), float(hi)]
