"""The χ² quantile of the innovation gates, from the standard library alone.

scipy's ``chi2.ppf`` costs the import of ``scipy.stats`` (seconds on a flight computer) for a number the filter
needs once per (probability, degrees of freedom). For integer k the survival function has a closed form,
Q(k/2, x/2) with Q(a + 1, h) = Q(a, h) + hᵃ e⁻ʰ / Γ(a + 1), starting from Q(1, h) = e⁻ʰ or Q(½, h) = erfc(√h);
the quantile is its root, found by Newton's method on the survival (no cancellation where gates live, p → 1).
"""

from __future__ import annotations

import math


def chi2_sf(x: float, dof: int) -> float:
    """P(X > x) for X ~ χ²(dof), dof a positive integer."""
    if x <= 0.0:
        return 1.0
    h = 0.5 * x
    if dof % 2 == 0:
        q, a = math.exp(-h), 1.0
    else:
        q, a = math.erfc(math.sqrt(h)), 0.5
    while a < 0.5 * dof:
        q += math.exp(a * math.log(h) - h - math.lgamma(a + 1.0))
        a += 1.0
    return q


def chi2_pdf(x: float, dof: int) -> float:
    """The χ²(dof) density at x > 0."""
    k = 0.5 * dof
    return math.exp((k - 1.0) * math.log(x) - 0.5 * x - k * math.log(2.0) - math.lgamma(k))


def chi2_ppf(prob: float, dof: int) -> float:
    """The χ²(dof) quantile of ``prob``: x with P(X ≤ x) = prob. The upper half only (0.5 ≤ prob < 1), where
    gates live and the survival is computed without cancellation."""
    if isinstance(dof, bool) or not isinstance(dof, int) or dof < 1:
        raise ValueError(f"dof must be a positive integer, not {dof!r}")
    if not 0.5 <= prob < 1.0:
        raise ValueError(f"prob must be in [0.5, 1), not {prob!r}")
    q = 1.0 - prob
    # Wilson–Hilferty start: within a few per cent here, where Newton converges in a handful of steps.
    c = 2.0 / (9.0 * dof)
    x = dof * (1.0 - c + _normal_isf(q) * math.sqrt(c)) ** 3
    last = math.inf
    for _ in range(100):
        step = (chi2_sf(x, dof) - q) / chi2_pdf(x, dof)
        if abs(step) <= 2.0 * math.ulp(x) or (abs(step) >= last and abs(step) < 1e-12 * x):
            return x + step  # converged, or the steps stopped shrinking at the rounding floor
        last = abs(step)
        x = x + step if x + step > 0.0 else 0.5 * x  # an overshoot through zero (dof 1 or 2 near the median)
    raise ArithmeticError(f"χ² quantile did not converge for prob={prob}, dof={dof}")


def _normal_isf(q: float) -> float:
    """The standard normal upper quantile of q ≤ 0.5 to about 4.5e-4 (Abramowitz & Stegun 26.2.23)."""
    t = math.sqrt(-2.0 * math.log(q))
    return t - (2.515517 + 0.802853 * t + 0.010328 * t * t) / (1.0 + 1.432788 * t + 0.189269 * t * t + 0.001308 * t**3)
