"""The gates' χ² quantile (companion.nav.chi2, standard library only) against scipy's."""

from __future__ import annotations

import pytest
from scipy.stats import chi2

from companion.nav.chi2 import chi2_ppf, chi2_sf
from companion.nav.filter import chi2_gate


@pytest.mark.parametrize("dof", range(1, 31))
def test_the_quantile_is_scipys_to_a_few_ulp(dof: int) -> None:
    for prob in (0.5, 0.9, 0.95, 0.99, 0.999, 0.9999, 0.99999, 0.999999, 1 - 1e-9):
        ref = chi2.ppf(prob, dof)
        assert chi2_ppf(prob, dof) == pytest.approx(ref, rel=2e-14, abs=0.0), (prob, dof)
        assert chi2_sf(ref, dof) == pytest.approx(chi2.sf(ref, dof), rel=1e-12)


def test_the_gate_uses_it() -> None:
    assert chi2_gate(0.9999, 3) == pytest.approx(chi2.ppf(0.9999, 3), rel=2e-14)


@pytest.mark.parametrize("prob, dof", [(0.4, 2), (1.0, 2), (0.0, 2), (0.99, 0), (0.99, 2.0), (0.99, True)])
def test_outside_its_domain_it_says_so(prob, dof) -> None:
    with pytest.raises(ValueError):
        chi2_ppf(prob, dof)
