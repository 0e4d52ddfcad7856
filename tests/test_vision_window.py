"""The sliding window of camera clones (filter.vision.mode = "window", companion/nav/vision_control.py): the
covariance owner's slot operations, the measurement's columns for a slot, and on a simulated flight that every
frame's tracks are used at most once, paired at the target baseline, and that the window beats the single pair."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pytest

from companion.analysis.experiment import run_once, summarize
from companion.nav import state as st
from companion.nav.config import FilterConfig, VisionConfig, apply_imu_profile
from companion.nav.covariance import Covariance
from companion.nav.filter import ErrorStateFilter, clone_slots
from companion.nav.gps import Measurement
from companion.nav.navigator import Navigator
from companion.nav.types import AidStatus
from companion.nav.vision import vision_measurement
from sitl.scenarios import make_scenario, simulate

from .conftest import random_error, random_state
from .test_vision_jacobian import _pair

N_CLONES = 4
N = st.n_state(N_CLONES)


def _random_covariance(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(N, N)) * 0.1
    return A @ A.T + np.eye(N) * 1e-3


def test_clone_into_a_slot_is_j_p_jt(rng: np.random.Generator) -> None:
    """Cloning into slot k replaces that slot's rows by J P Jᵀ's (δr − δv·dt, φ) and leaves the other slots."""
    P = _random_covariance(rng)
    cov = Covariance(P, N_CLONES)
    dt_back = 0.07
    J = np.eye(N)
    cp, ca = st.clone_slices(2)
    J[cp.start : ca.stop] = 0.0
    J[cp, st.POS] = np.eye(3)
    J[cp, st.VEL] = -dt_back * np.eye(3)
    J[ca, st.ATT] = np.eye(3)
    cov.clone(dt_back, 2)
    np.testing.assert_allclose(cov.P, J @ P @ J.T, rtol=1e-12, atol=1e-15)
    keep = [i for i in range(N) if not cp.start <= i < ca.stop]
    np.testing.assert_array_equal(cov.P[np.ix_(keep, keep)], P[np.ix_(keep, keep)])


def test_drop_clone_marginalizes_only_its_slot(rng: np.random.Generator) -> None:
    P = _random_covariance(rng)
    cov = Covariance(P, N_CLONES)
    cov.drop_clone(1)
    b = slice(st.clone_slices(1)[0].start, st.n_state(2))
    assert not np.any(cov.P[b, :]) and not np.any(cov.P[:, b])
    keep = [i for i in range(N) if not b.start <= i < b.stop]
    np.testing.assert_array_equal(cov.P[np.ix_(keep, keep)], P[np.ix_(keep, keep)])
    cov.drop_clone()
    assert not np.any(cov.P[st.N_CORE :, :]) and np.array_equal(cov.P[: st.N_CORE, : st.N_CORE], P[:15, :15])


def test_reset_with_several_clones_is_g_p_gt(rng: np.random.Generator) -> None:
    P = _random_covariance(rng)
    cov = Covariance(P, N_CLONES)
    dx = np.concatenate([random_error(rng)] + [random_error(rng, clone=True)[15:] for _ in range(N_CLONES)])
    G = np.eye(N)
    G[st.ATT, st.ATT] = st.reset_jacobian(dx[st.ATT])
    for k in (0, 3):
        ca = st.clone_slices(k)[1]
        G[ca, ca] = st.reset_jacobian(dx[ca])
    want = G @ P @ G.T
    cov.reset(dx, [0, 3])
    np.testing.assert_allclose(cov.P, 0.5 * (want + want.T), rtol=1e-12, atol=1e-15)


def test_a_narrow_measurement_has_zero_columns_for_the_further_clones(rng: np.random.Generator) -> None:
    """A 21-column H (GPS) fused into a window-sized state gives the same update as its zero-padded form."""
    cfg = FilterConfig(vision=VisionConfig(mode="window", window_length=N_CLONES))
    assert clone_slots(cfg) == N_CLONES
    nav = random_state(rng)
    a, b = ErrorStateFilter(cfg, nav.copy()), ErrorStateFilter(cfg, nav.copy())
    for f in (a, b):
        f.clone(0.0, 3)
    H = rng.normal(size=(3, st.N_STATE))
    y = rng.normal(size=3) * 0.1
    R = np.eye(3) * 4.0
    a.fuse(Measurement("gps_pos", 0.0, y, H, R), 0.999999)
    b.fuse(Measurement("gps_pos", 0.0, y, np.pad(H, ((0, 0), (0, N - st.N_STATE))), R), 0.999999)
    np.testing.assert_array_equal(a.P, b.P)
    assert a.P.shape == (N, N)


@lru_cache(maxsize=1)
def _flight() -> tuple[list[AidStatus], Navigator, int]:
    """20 s of the paper flight (vision on, window mode) through a navigator: every vision status record."""
    cfg = apply_imu_profile(FilterConfig(), "paper")
    cfg.vision.mode = "window"
    sim = simulate(make_scenario("paper", duration_s=20.0), seed=5, camera=True)
    t0 = sim.truth.nav_state(0.0)
    nav = Navigator(cfg, initial=t0)
    out: list[AidStatus] = []
    frames = 0
    for _, kind, item in sim.events():
        (nav.imu, nav.gps, nav.frame)[kind](item)
        frames += kind == 2
        out += [s for s in nav.pop_statuses() if s.source == "vision"]
    return out, nav, frames


def test_every_frame_is_used_at_most_once_and_pairs_at_the_target_baseline() -> None:
    statuses, nav, frames = _flight()
    fused = [s for s in statuses if s.fused]
    used = [s.time_s for s in fused] + [s.extra["key_time_s"] for s in fused]
    assert len(used) == len(set(used))  # no frame's pixel noise in two fused measurements
    # About one measurement per two frames once the first clone is a baseline old (the paper mode: 1 per 15).
    assert len(fused) > 0.4 * frames, (len(fused), frames)
    target = nav.cfg.vision.target_baseline_m
    base = np.array([s.extra["baseline_m"] for s in fused])
    assert np.all(np.abs(base - target) < 0.1 * target), base
    assert max(s.extra.get("window", 0.0) for s in statuses) <= nav.cfg.vision.window_length
    # The clones in the filter are the window's, and their nominal states are those of the frames.
    f = nav.filter
    assert f is not None
    slots = {k for k, _ in nav.vision.window}
    assert slots == {k for k, c in enumerate(f.clones) if c is not None}
    for k, fr in nav.vision.window:
        assert f.clones[k].time_s == pytest.approx(fr.time_s, abs=1e-9)


def test_the_window_measurement_uses_its_slot_columns() -> None:
    """H of a pair against clone slot k carries the slot-0 H's clone columns in slot k's and nothing in others."""
    key, cur, f1, f2, cfg = _pair(np.random.default_rng(3), 0.4, 0.05, 11.0)
    m0, _, _, _ = vision_measurement(key, cur, f1, f2, 0.02, cfg, np.random.default_rng(0))
    m3, _, _, _ = vision_measurement(key, cur, f1, f2, 0.02, cfg, np.random.default_rng(0), 3, N)
    assert m0 is not None and m3 is not None
    cp, ca = st.clone_slices(3)
    np.testing.assert_array_equal(m3.H[:, : st.N_CORE], m0.H[:, : st.N_CORE])
    np.testing.assert_array_equal(m3.H[:, cp.start : ca.stop], m0.H[:, st.N_CORE :])
    others = [i for i in range(st.N_CORE, N) if not cp.start <= i < ca.stop]
    assert not np.any(m3.H[:, others])


def test_the_window_beats_the_single_pair_on_the_paper_run() -> None:
    """Run 0 of the paper experiment (its +10° attitude errors): heading RMS 20–60 s and the filter's own σ at
    60 s, window against pair."""
    w = summarize(run_once(0, vision=True, paper_case=True, vision_mode="window"))
    p = summarize(run_once(0, vision=True, paper_case=True, vision_mode="pair"))
    assert w["heading_rms_deg_20_60"] <= 0.15, w
    assert w["heading_sd_deg_60s"] < 0.7 * p["heading_sd_deg_60s"], (w, p)
    assert w["roll_rms_deg_10_60"] <= 0.2 and w["pitch_rms_deg_10_60"] <= 0.2
    assert math.isfinite(p["heading_rms_deg_20_60"])


@pytest.fixture(scope="module")
def mc50() -> dict:
    """`make mc`'s Monte Carlo (50 runs, seeds 0–49) with the window."""
    from pathlib import Path
    from tempfile import TemporaryDirectory

    from companion.analysis.experiment import run_experiment

    with TemporaryDirectory() as d:
        return run_experiment(Path(d), vision=True, seed=0, runs=50, progress=False, vision_mode="window")


@pytest.mark.slow
def test_monte_carlo_heading_with_the_window(mc50: dict) -> None:
    """Heading RMS over 20–60 s: median ≤ 0.15°, 90th percentile ≤ 0.3°, every run ≤ 0.4° (single pair: 0.25°,
    0.39°, 0.53°); attitude ANEES over 20–60 s inside its 95% bounds."""
    h = np.array([r["heading_rms_deg_20_60"] for r in mc50["runs"]])
    assert np.median(h) <= 0.15 and np.percentile(h, 90) <= 0.3 and h.max() <= 0.4, (np.median(h), h.max())
    s = mc50["summary"]
    lo, hi = s["anees_att_bounds"]
    assert lo <= s["anees_att"] <= hi, s


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="not met: attitude ANEES 4.31 over 10–20 s, the runs with the largest "
                   "initial errors (up to 30°) still converging (docs/vision_window.md)")  # fmt: skip
def test_monte_carlo_transient_with_the_window(mc50: dict) -> None:
    s = mc50["summary"]
    lo, hi = s["anees_att_bounds"]
    assert lo <= s["anees_att_10_20"] <= hi, s


def test_a_direction_less_certain_than_the_limit_is_refused() -> None:
    """``max_direction_sd_deg``: a solved pair whose direction's 1σ exceeds it is refused as ``low_parallax``, one
    just inside it is measured; the σ is the angle a 1σ step of (u_T, v_T) turns t = (u_T, v_T, 1) by, at most."""
    from companion.nav.vision import direction_sd_rad

    # On the axis a step δu turns t by δu; at u_T = 1 by at most δu / √2 (exactly, to first order, for δv).
    assert direction_sd_rad(np.zeros(2), np.diag([1e-6, 4e-6])) == pytest.approx(2e-3)
    assert direction_sd_rad(np.array([1.0, 0.0]), np.diag([1e-6, 4e-6])) == pytest.approx(2e-3 / math.sqrt(2.0))
    rng = np.random.default_rng(5)
    uv, cov = np.array([0.4, -0.2]), np.array([[4e-6, 1e-6], [1e-6, 2e-6]])
    t0 = np.array([*uv, 1.0]) / math.hypot(1.0, *uv)
    draws = rng.multivariate_normal(uv, cov, 20_000)
    t = np.column_stack([draws, np.ones(len(draws))])
    angles = np.arccos(np.clip((t / np.linalg.norm(t, axis=1)[:, None]) @ t0, -1.0, 1.0))
    assert math.sqrt(np.mean(angles**2) / 2.0) <= direction_sd_rad(uv, cov) * 1.02  # the bound holds per axis

    key, cur, f1, f2, cfg = _pair(np.random.default_rng(3), 0.4, 0.05, 11.0)
    m, reason, _, _ = vision_measurement(key, cur, f1, f2, 0.0, cfg, np.random.default_rng(0))
    assert m is not None, reason
    sd_deg = math.degrees(direction_sd_rad(_measured_uv(m, key, cur, cfg), m.R[:2, :2]))
    for limit, verdict in ((sd_deg * 1.01, "ok"), (sd_deg * 0.99, "low_parallax")):
        cfg.max_direction_sd_deg = limit
        m_l, reason, _, _ = vision_measurement(key, cur, f1, f2, 0.0, cfg, np.random.default_rng(0))
        assert reason == verdict and (m_l is None) == (verdict != "ok"), (limit, sd_deg)


def _measured_uv(m: Measurement, key, cur, cfg: VisionConfig) -> np.ndarray:
    """The measured (u_T, v_T) back from the innovation y = predicted − measured."""
    from companion.nav.vision import predict_geometry

    T = predict_geometry(key, cur, cfg).T_c1
    return T[:2] / T[2] - m.y[:2]
