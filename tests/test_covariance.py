"""The error covariance has one owner (:class:`companion.nav.covariance.Covariance`): read-only outside it, and
changed only through its named operations."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from companion.nav import state as st
from companion.nav.config import FilterConfig
from companion.nav.covariance import Covariance
from companion.nav.filter import ErrorStateFilter, initial_covariance

from .conftest import random_state

ROOT = Path(__file__).resolve().parents[1]
OWNER = {ROOT / "companion" / "nav" / "covariance.py"}
# Writes of P: an assignment to P or to a slice of it, an in-place operator on it, or a reach into the engine.
WRITE = re.compile(r"\.P(\[[^\]]*\])?\s*([-+*/@]?=)(?!=)|\.kf\.P\b|\b_kf\b|setflags\(write=True|writeable\s*=\s*True")


def test_the_covariance_is_read_only_outside_its_owner(rng: np.random.Generator) -> None:
    f = ErrorStateFilter(FilterConfig(), random_state(rng))
    before = f.P.copy()
    with pytest.raises(ValueError, match="read-only"):
        f.P[st.ATT, st.ATT] = 0.0
    with pytest.raises(ValueError, match="read-only"):
        f.P[8, 8] += 1.0
    assert np.array_equal(f.P, before)


def test_no_module_or_test_writes_the_covariance() -> None:
    """Outside the owner nothing assigns to P or reaches into the filterpy engine that holds it."""
    offenders = []
    for path in sorted(p for d in ("companion", "tests", "bench", "sitl", "fuzz") for p in (ROOT / d).rglob("*.py")):
        if path in OWNER or path == Path(__file__).resolve():
            continue
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if WRITE.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_the_write_pattern_catches_writes() -> None:
    """The scan above would see each way of writing P (so its silence means something)."""
    for line in ("f.kf.P = P", "f.P[st.ATT, st.ATT] = A", "nav.filter.P[8, 8] += 1.0", "self._kf.x = x", "f.P = Q"):
        assert WRITE.search(line), line
    for line in ("P = f.P", "d = f.P[8, 8]", "assert a.P[0, 0] == b.P[0, 0]", "x = f.P[:15, :15].copy()"):
        assert not WRITE.search(line), line


def test_forget_uncorrelates_the_states_and_sets_their_sigma(rng: np.random.Generator) -> None:
    A = rng.normal(size=(st.N_CORE, st.N_CORE)) * 0.1
    f = ErrorStateFilter(FilterConfig(), random_state(rng), A @ A.T + np.eye(st.N_CORE) * 1e-3)
    before = f.P.copy()
    f.forget(st.VEL, [10.0, 10.0, 5.0])
    f.forget([st.HEADING], 0.3)
    idx = [3, 4, 5, 8]
    np.testing.assert_array_equal(np.diag(f.P)[idx], [100.0, 100.0, 25.0, 0.09])
    off = f.P[idx].copy()
    off[range(4), idx] = 0.0
    assert not np.any(off) and not np.any(f.P[:, idx][[i for i in range(st.N_STATE) if i not in idx]])
    keep = [i for i in range(st.N_CORE) if i not in idx]
    np.testing.assert_array_equal(f.P[np.ix_(keep, keep)], before[np.ix_(keep, keep)])
    with pytest.raises(ValueError, match="standard deviations"):
        f.forget(st.POS, [1.0, 2.0])


def test_initial_covariance_of_the_wrong_shape_is_refused(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match="P0 must be"):
        ErrorStateFilter(FilterConfig(), random_state(rng), np.eye(9))
    full = np.zeros((st.N_STATE, st.N_STATE))
    full[: st.N_CORE, : st.N_CORE] = initial_covariance(FilterConfig())
    cov = Covariance(full)
    np.testing.assert_array_equal(cov.P, full)


def test_reset_keeps_a_placeholder_heading_out_of_the_tilt() -> None:
    """The ESKF reset after a tilt correction: with a known heading (σ 2°) G P Gᵀ's first-order BCH term moves
    a little heading variance into the tilt; with the heading a placeholder (σ π, tilt only) none, where the full
    G would add (½·φ̂_E·π)² to the north tilt's variance, more than the tilt's own."""
    dx = np.zeros(st.N_STATE)
    dx[st.ATT] = (2e-3, 3e-3, 0.0)  # a 0.1-0.2° tilt correction
    tilt_var = (0.2 * np.pi / 180) ** 2
    for heading_sd, want_extra in ((np.radians(2.0), (0.5 * 3e-3 * np.radians(2.0)) ** 2), (np.pi, 0.0)):
        P0 = np.eye(st.N_CORE) * 1e-6
        P0[st.ATT, st.ATT] = np.diag([tilt_var, tilt_var, heading_sd**2])
        cov = Covariance(P0)
        cov.reset(dx, [])
        assert cov.P[st.ATT.start, st.ATT.start] == pytest.approx(tilt_var + want_extra, rel=1e-6)
        assert cov.P[st.HEADING, st.HEADING] >= heading_sd**2
    full = st.reset_jacobian(dx[st.ATT])
    assert (full[0, 2] * np.pi) ** 2 > tilt_var  # what the full G would have added
