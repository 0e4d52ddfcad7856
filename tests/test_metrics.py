"""The one scoring module (companion/nav/metrics.py) the experiments, validations, replay and simulator share."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from companion.nav.metrics import anees_bounds, angle_diff, max_abs, rms, wrap_deg


def test_rms_and_max_of_nothing_are_nan() -> None:
    assert rms([3.0, -4.0]) == pytest.approx(math.sqrt(12.5)) and max_abs([3.0, -4.0]) == 4.0
    assert math.isnan(rms([])) and math.isnan(max_abs(np.zeros(0)))


def test_angle_difference_across_pi_is_small() -> None:
    d = angle_diff([math.pi - 0.1, -math.pi + 0.1], [-math.pi + 0.1, math.pi - 0.1])
    np.testing.assert_allclose(d, [-0.2, 0.2], atol=1e-12)
    assert wrap_deg([182.0, -190.0, 180.0]).tolist() == pytest.approx([-178.0, 170.0, -180.0])


def test_anees_bounds_are_the_chi2_of_the_mean() -> None:
    """n runs of dof each: χ²(n·dof)/n at 2.5% and 97.5%, bit for bit as the validations computed them before."""
    for n, dof in [(1, 1), (10, 3), (50, 3), (523, 3)]:
        assert anees_bounds(n, dof) == [float(x) for x in chi2.ppf([0.025, 0.975], n * dof) / n]
    lo, hi = anees_bounds(50, 3)
    assert lo < 3.0 < hi
    assert all(math.isnan(x) for x in anees_bounds(0, 3))
