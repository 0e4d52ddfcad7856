"""The paper's experiment (section 5): the negative result without vision, our bars with it, and honesty."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from companion.analysis.experiment import COLUMNS, run_experiment, run_once, summarize


@pytest.fixture(scope="module")
def no_vision():
    return summarize(run_once(0, vision=False, paper_case=True))


@pytest.fixture(scope="module")
def vision_run():
    return run_once(0, vision=True, paper_case=True)


@pytest.fixture(scope="module")
def vision(vision_run):
    return summarize(vision_run)


def test_heading_does_not_converge_without_vision(no_vision) -> None:
    s = no_vision
    assert s["heading_err_deg_60s"] >= 0.8 * s["heading_err_deg_0s"]
    # Observability, independent of the bias sign: the filter's own heading σ stays large too.
    assert s["heading_sd_deg_60s"] > 3.0
    assert s["roll_rms_deg_10_60"] < 1.0 and s["pitch_rms_deg_10_60"] < 1.0  # the paper's < 1° after 10 s


def test_vision_meets_our_bar(vision) -> None:
    s = vision
    assert s["heading_err_deg_10s"] < 1.0
    assert s["heading_rms_deg_20_60"] <= 0.3
    assert s["roll_rms_deg_10_60"] <= 0.2 and s["pitch_rms_deg_10_60"] <= 0.2
    assert s["vel_rms_mps_10_60"] < 0.2


def test_vision_heading_stays_below_1deg_from_10s(vision_run) -> None:
    """'Below 1° by 10 s' as a bound on every epoch from 10 s on, not only the one at 10 s."""
    r = vision_run
    yaw = np.abs(r.err[r.t >= 10.0, 2])
    assert yaw.max() < 1.0, yaw.max()


def _mc(runs: int) -> dict:
    from pathlib import Path
    from tempfile import TemporaryDirectory

    with TemporaryDirectory() as d:
        return run_experiment(Path(d), vision=True, seed=100, runs=runs, progress=False)["summary"]


def test_monte_carlo_attitude_consistent_ci() -> None:
    """ANEES of the attitude states over 20–60 s inside its 95% two-sided χ² bounds (reduced set for CI: 10 runs).
    The 10–20 s convergence transient is reported apart (overconfident heading after the GPS-only phase)."""
    s = _mc(10)
    lo, hi = s["anees_att_bounds"]
    assert lo <= s["anees_att"] <= hi, s


@pytest.mark.slow
def test_monte_carlo_attitude_consistent_50() -> None:
    s = _mc(50)
    lo, hi = s["anees_att_bounds"]
    assert lo <= s["anees_att"] <= hi, s


def test_cli_writes_outputs(tmp_path) -> None:
    out = tmp_path / "exp"
    r = subprocess.run(
        [sys.executable, "-m", "companion.cli", "experiment", "paper", "--out", str(out), "--no-vision"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    for key in (
        "heading_err_deg_10s",
        "heading_err_deg_20s",
        "heading_err_deg_60s",
        "heading_rms_deg_20_60",
        "roll_rms_deg_10_60",
        "pitch_rms_deg_10_60",
        "vel_rms_mps_10_60",
        "pos_rms_m_10_60",
    ):
        assert isinstance(m["summary"][key], float)
    assert len(m["runs"]) == 1
    header = (out / "errors.csv").read_text().splitlines()[0].split(",")
    assert header == COLUMNS + ["sd_" + c for c in COLUMNS[1:]]
    data = np.loadtxt(out / "errors.csv", delimiter=",", skiprows=1)
    assert data.shape[1] == 19 and data[-1, 0] == pytest.approx(60.0)
    assert (out / "fig6.png").stat().st_size > 10_000


def test_cli_bad_arguments_one_line() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "companion.cli", "experiment", "paper", "--runs", "0", "--out", "/tmp/x"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "companion.cli", "experiment", "paper"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_tilt_heading_noise_keeps_the_heading_sigma_honest_without_vision() -> None:
    """Without vision the tilt error's spurious specific force makes the heading look observable: its σ falls to
    5.7° by 10 s while the error stays near 10°. With filter.tilt_heading_noise the σ stays above 9° and the
    error within it; the heading still does not converge (the paper's negative result)."""
    from companion.nav.config import FilterConfig, apply_imu_profile

    runs = {}
    for on in (False, True):
        cfg = apply_imu_profile(FilterConfig(), "paper")
        cfg.tilt_heading_noise = on
        runs[on] = run_once(0, vision=False, paper_case=True, cfg=cfg)
    w = (runs[True].t >= 10.0) & (runs[True].t <= 20.0)
    assert runs[False].sd[w, 2].max() < 6.5
    assert runs[True].sd[w, 2].min() > 9.0
    assert np.mean((runs[True].err[w, 2] / runs[True].sd[w, 2]) ** 2) < 2.0
    assert summarize(runs[True])["heading_err_deg_60s"] >= 0.8 * summarize(runs[True])["heading_err_deg_0s"]
