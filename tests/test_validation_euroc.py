"""`companion validate euroc` on a shortened window of the real EuRoC V1_01 IMU.

The window is the first 60 s (scored after 20 s, as the full run is), seed 0. The full 145 s sequence, pyins and the
Monte Carlo ANEES run under ``-m slow``. Also here: the regression test of the fix to
:func:`companion.nav.epipolar.refine_motion` that this validation exposed (it needs no data).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.nav.rotation import quat_to_dcm, rotvec_to_dcm

from .conftest import shared_data

WINDOW_S = 60.0
SEED = 0


@pytest.fixture(scope="module")
def v():
    from companion.analysis.validation import euroc

    return euroc


@pytest.fixture(scope="module")
def seq(v):
    return v.load_sequence(shared_data("euroc_v1_01"))


@pytest.fixture(scope="module")
def window(v, seq):
    """Synthesized GPS and tracks for the window, and our filter with and without vision on them."""
    g = v.generators(SEED)
    gps = v.synthesize_gps(seq, g["gps"], WINDOW_S)
    tracks = v.synthesize_tracks(seq, v.room_landmarks(g["landmarks"]), g["pixels"], WINDOW_S)
    yaw0 = math.radians(v.INITIAL_YAW_ERROR_DEG)
    runs = {
        vision: v.run_navigator(seq, v.validation_config(seq, vision), gps, tracks.frames, WINDOW_S, yaw0, str(vision))
        for vision in (True, False)
    }
    return gps, tracks, runs


def test_frames_and_extrinsics_are_the_documented_ones(v, seq) -> None:
    """cam0 parsed from its YAML; the body FRD relabelling puts gravity down and cam0 near a nose camera."""
    m = seq.cam0.model
    assert (m.width_px, m.height_px, m.fx_px, m.fy_px, m.cx_px, m.cy_px) == (
        752,
        480,
        458.654,
        457.296,
        367.215,
        248.375,
    )
    assert m.distortion == "radtan" and m.distortion_coeffs[0] == pytest.approx(-0.28340811)
    assert seq.cam0.rate_hz == 20.0
    # At rest the mean specific force, mapped through the truth attitude, points up (NED: −g on the down axis).
    f_n = seq.C_b_n[0] @ seq.accel_b_mps2[:100].mean(axis=0)
    assert abs(f_n[2] + 9.8) < 0.1 and np.hypot(f_n[0], f_n[1]) < 0.2
    from companion.nav.rotation import C_B_C_NOSE, dcm_to_rotvec

    assert np.degrees(np.linalg.norm(dcm_to_rotvec(seq.cam0.C_b_c @ C_B_C_NOSE.T))) < 2.0
    assert np.linalg.norm(seq.cam0.lever_arm_b_m) == pytest.approx(0.0683, abs=1e-3)


def test_synthesized_tracks_reproject_with_the_truth_pose(v, seq, window) -> None:
    """An independent chain, straight from the files (truth quaternion and position in the Vicon world, T_BS,
    OpenCV's projection), reprojects the landmarks onto the synthesized pixels to within the 2 px noise: this
    proves the world → NED → body → camera chain of the synthesis, extrinsics included."""
    from companion.analysis.data import euroc

    _, tracks, _ = window
    data = shared_data("euroc_v1_01")
    tr = euroc.load_truth(data / "truth_20hz.csv")
    fs = cv2.FileStorage(str(data / "cam0_sensor.yaml"), cv2.FILE_STORAGE_READ)
    node = fs.getNode("T_BS").getNode("data")
    T_BS = np.array([node.at(i).real() for i in range(16)]).reshape(4, 4)
    fs.release()
    K, D = seq.cam0.model.K, seq.cam0.model.D
    residuals = []
    n_tracks = []
    for j in range(0, len(tracks.frames), 7):
        i = int(tracks.truth_index[j])
        R_ws = quat_to_dcm(tr.q_s_w[i])
        R_wc = R_ws @ T_BS[:3, :3]
        p_wc = tr.pos_w_m[i] + R_ws @ T_BS[:3, 3]
        ids = tracks.frames[j].ids
        x_c = (tracks.landmarks_w[ids] - p_wc) @ R_wc  # R_wcᵀ (L − p)
        px, _ = cv2.projectPoints(x_c.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
        residuals.append(tracks.px[j] - px.reshape(-1, 2))
        n_tracks.append(len(ids))
        # Every landmark in front and inside the image is a track, and every track is one of those.
        x_all = (tracks.landmarks_w - p_wc) @ R_wc
        front = np.flatnonzero(x_all[:, 2] > v.MIN_DEPTH_M)
        p_all, _ = cv2.projectPoints(x_all[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
        p_all = p_all.reshape(-1, 2)
        inside = (p_all[:, 0] >= 0) & (p_all[:, 0] <= 751) & (p_all[:, 1] >= 0) & (p_all[:, 1] <= 479)
        assert set(front[inside].tolist()) == set(ids.tolist())
    r = np.concatenate(residuals)
    rms = np.sqrt(np.mean(r**2, axis=0))
    print(f"\nreprojection with the truth pose: {len(r)} tracks, RMS {rms.round(3)} px, max {np.abs(r).max():.2f} px")
    assert np.median(n_tracks) > 60
    np.testing.assert_allclose(rms, v.PIXEL_SIGMA_PX, rtol=0.05)
    assert np.abs(np.mean(r, axis=0)).max() < 0.1
    assert np.abs(r).max() < 6 * v.PIXEL_SIGMA_PX


def test_heading_bar_with_vision_and_no_vision_clearly_worse(v, window) -> None:
    _, _, runs = window
    s_v, s_n = v.summarize(runs[True]), v.summarize(runs[False])
    print(
        f"\nEuRoC V1_01 0–{WINDOW_S:.0f} s, heading RMS after 20 s: vision {s_v['heading_rms_deg']:.2f}°, "
        f"no vision {s_n['heading_rms_deg']:.2f}°; roll/pitch {s_v['roll_rms_deg']:.2f}°/{s_v['pitch_rms_deg']:.2f}°; "
        f"vision {s_v['counters']}"
    )
    assert s_v["heading_rms_deg"] <= v.HEADING_RMS_BAR_DEG
    assert s_n["heading_rms_deg"] >= 2.0 * s_v["heading_rms_deg"]
    assert s_v["counters"]["vision.fused"] >= 15
    assert s_v["roll_rms_deg"] < 1.0 and s_v["pitch_rms_deg"] < 1.0


def test_heading_nees_finite_and_consistent(v, window) -> None:
    """Heading NEES (1 DOF) after 20 s: finite everywhere, mean inside [0.1, χ²₁(95%) = 3.84] and at least 90% of
    the epochs below χ²₁(95%) (95% expected for a consistent filter)."""
    _, _, runs = window
    r = runs[True]
    nees = r.heading_nees
    assert np.all(np.isfinite(nees)) and np.all(r.sd[:, 2] > 0)
    s = v.summarize(r)
    frac = s["heading_nees_frac_below_chi2_95"]
    print(f"\nheading NEES after 20 s: mean {s['heading_nees_mean']:.2f}, {frac:.0%} of epochs ≤ 3.84")
    assert 0.1 <= s["heading_nees_mean"] <= v.CHI2_1_95
    assert s["heading_nees_frac_below_chi2_95"] >= 0.9


def test_the_window_on_the_same_data(v, seq, window) -> None:
    """The sliding window of clones on the same 60 s: every frame's tracks in a clone or a pair, so several times
    the single pair's fused updates (70 against 16 with the 5° direction limit), the heading bar met and its NEES
    inside the pair's bound."""
    gps, tracks, runs = window
    r = v.run_navigator(seq, v.validation_config(seq, True, "window"), gps, tracks.frames, WINDOW_S,
                        math.radians(v.INITIAL_YAW_ERROR_DEG), "window")  # fmt: skip
    s, s_pair = v.summarize(r), v.summarize(runs[True])
    c, c_pair = s["counters"], s_pair["counters"]
    print(f"\nwindow 0–{WINDOW_S:.0f} s: heading RMS {s['heading_rms_deg']:.2f}° "
          f"(pair {s_pair['heading_rms_deg']:.2f}°), NEES mean {s['heading_nees_mean']:.2f}, "
          f"fused {c['vision.fused']} (pair {c_pair['vision.fused']})")  # fmt: skip
    assert c["vision.fused"] >= 3 * c_pair["vision.fused"]
    assert c["vision.keyframe"] >= c["vision.fused"]  # the other frames became clones
    assert s["heading_rms_deg"] <= v.HEADING_RMS_BAR_DEG
    assert 0.1 <= s["heading_nees_mean"] <= v.CHI2_1_95


@pytest.mark.parametrize("mistake", ["yaw_10deg", "inverse"])
def test_a_wrong_camera_mounting_breaks_the_heading_bar(v, seq, window, mistake: str) -> None:
    """The negative control: the same tracks with the filter told a wrong C_b_c. A 10° error about the camera's
    y axis (heading) fuses and biases the heading past the bar; using T_BS the wrong way round (its inverse)
    makes every measurement look off-axis or fail its gate, so nothing is fused and vision no longer helps."""
    gps, tracks, _ = window
    cfg = v.validation_config(seq, True)
    C = seq.cam0.C_b_c
    cfg.vision.C_b_c = rotvec_to_dcm(np.radians([0.0, 10.0, 0.0])) @ C if mistake == "yaw_10deg" else C.T
    r = v.run_navigator(seq, cfg, gps, tracks.frames, WINDOW_S, math.radians(v.INITIAL_YAW_ERROR_DEG), mistake)
    s = v.summarize(r)
    print(f"\n{mistake}: heading RMS {s['heading_rms_deg']:.2f}°, vision fused {s['counters'].get('vision.fused', 0)}")
    assert s["heading_rms_deg"] > v.HEADING_RMS_BAR_DEG
    if mistake == "inverse":
        assert s["counters"].get("vision.fused", 0) == 0


def test_real_frames_are_refused_for_zero_baseline(v, seq) -> None:
    """The 40 real cam0 frames (0–1.95 s, standing still: ~2 mm of motion) through the camera worker's tracker
    and into the navigator on the real IMU: every vision attempt is refused with the documented reason (the
    baseline is too short), recorded in the AidStatus records and counted, and nothing is fused."""
    r = v.run_real_frames(seq, np.random.default_rng(SEED), shared_data("euroc_v1_01"))
    vision = [s for s in r.statuses if s.source == "vision"]
    assert len(vision) == 40  # one record per frame: nothing silently ignored
    attempts = [s for s in vision if s.reason not in ("keyframe", "waiting_baseline")]
    print(
        "\nreal frames:",
        [(round(s.time_s, 2), s.reason, {k: round(x, 3) for k, x in s.extra.items()}) for s in attempts],
    )
    assert attempts and not any(s.fused for s in vision)
    assert {s.reason for s in attempts} == {"low_baseline"}
    for s in attempts:
        assert s.extra["baseline_m"] < v.VISION_MIN_BASELINE_M
        assert s.extra["tracks"] >= 60  # real tracks were there: refused for the geometry, not for want of tracks
    assert r.counters.get("vision.fused", 0) == 0 and r.counters["vision.low_baseline"] == len(attempts)


def test_refine_motion_is_unbiased_for_off_axis_motion() -> None:
    """Regression test of the refine_motion fix: with off-axis translation and room depths, reweighting with
    the weights frozen per iteration (the code before) pulled (u_T, v_T) towards the optical axis (mean NEES
    12.1 here, bias −0.087 on u_T = 1.33); Gauss–Newton on the Sampson errors is unbiased and consistent."""
    from companion.nav.epipolar import refine_motion, solve_translation

    rng = np.random.default_rng(8)
    T = np.array([0.4, 0.1, 0.3])  # 54° off the optical axis
    X1 = np.column_stack([rng.uniform(-3, 3, 100), rng.uniform(-2, 2, 100), rng.uniform(2, 6, 100)])
    R_c = rotvec_to_dcm(np.array([0.0, 0.02, 0.0]))
    X2 = (X1 - T) @ R_c
    m1, m2 = X1[:, :2] / X1[:, 2:], X2[:, :2] / X2[:, 2:]
    sigma = 2.0 / 458.0
    nees, err = [], []
    for k in range(100):
        n1 = m1 + rng.normal(0, sigma, m1.shape)
        n2 = m2 + rng.normal(0, sigma, m2.shape)
        sol = refine_motion(n1, n2, R_c, sigma, solve_translation(n1, n2, R_c, sigma, np.random.default_rng(k)))
        assert sol.ok
        e = np.concatenate([sol.uv_T - T[:2] / T[2], sol.theta])
        err.append(e)
        nees.append(e @ np.linalg.solve(sol.cov, e))
    bias = np.abs(np.mean(err, axis=0)) / np.std(err, axis=0)
    print(f"\nrefine_motion off-axis: mean NEES {np.mean(nees):.2f} (5 expected), |bias|/σ {bias.round(2)}")
    assert 4.0 < np.mean(nees) < 6.2
    assert bias.max() < 0.4


def test_command_line_on_a_short_window(v, tmp_path: Path) -> None:
    """`companion validate euroc` end to end (no peer): exit 0, the table, metrics.json and the figures."""
    import json

    from companion.cli import main

    shared_data("euroc_v1_01", "imu0.csv")  # the command finds the data as the fixture does
    assert main(["validate", "euroc", "--out", str(tmp_path), "--duration", "25", "--no-peer"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert [r["name"] for r in m["runs"]] == ["ours, vision", "ours, vision (window)", "ours, no vision"]
    assert m["vision_modes"] == ["pair", "window"]
    assert m["real_frames"]["fused"] == 0 and m["duration_s"] == pytest.approx(25.0, abs=0.05)
    for name in ("ours_vision.png", "ours_vision_window.png", "ours_no_vision.png", "heading_nees.png",
                 "heading_nees_window.png"):  # fmt: skip
        assert (tmp_path / name).stat().st_size > 10_000
    one = tmp_path / "window"
    assert main(["validate", "euroc", "--out", str(one), "--duration", "25", "--no-peer",
                 "--vision-mode", "window"]) == 0  # fmt: skip
    assert [r["name"] for r in json.loads((one / "metrics.json").read_text())["runs"]] == [
        "ours, vision (window)",
        "ours, no vision",
    ]
    assert main(["validate", "euroc", "--out", str(tmp_path), "--duration", "10"]) == 2
    with pytest.raises(SystemExit) as e:  # argparse: --out is required
        main(["validate", "euroc", "--duration", "30"])
    assert e.value.code == 2


@pytest.fixture(scope="module")
def full(v, tmp_path_factory):
    """The whole 145 s, pyins as peer (position only, and position + velocity), 10 Monte Carlo runs of each vision
    mode (the single pair, the window): `companion validate euroc --runs 10`."""
    out = tmp_path_factory.mktemp("full")
    m = v.run_validation(out, seed=SEED, runs=10, data_dir=shared_data("euroc_v1_01"), progress=False)
    v.print_table(m)
    return m


@pytest.mark.slow
def test_full_sequence_with_peer_and_monte_carlo(v, full) -> None:
    m = full
    pair, window, no_vision, pyins_pos = m["runs"][:4]
    assert m["bar_met"] and max(pair["heading_rms_deg"], window["heading_rms_deg"]) <= v.HEADING_RMS_BAR_DEG
    assert no_vision["heading_rms_deg"] > max(pair["heading_rms_deg"], window["heading_rms_deg"])
    assert pyins_pos["heading_rms_deg"] > 10.0  # position-only aiding leaves the heading poorly observable here
    for mode in ("pair", "window"):
        mc = m["monte_carlo_by_mode"][mode]
        lo, hi = mc["heading_anees_bounds_95"]
        assert lo < mc["heading_anees"] < hi, (mode, mc["heading_anees"])


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="held by the GPS velocity, not by the tracks (docs/vision_window.md)")
def test_window_meets_the_one_degree_heading_target(full) -> None:
    """The window's target on 10 seeds: heading RMS median ≤ 1.0°, every run ≤ 1.5° (docs/vision_window.md has
    the measured figures and why the tracks cannot reach it here)."""
    per_run = full["monte_carlo_by_mode"]["window"]["heading_rms_deg_per_run"]
    assert np.median(per_run) <= 1.0 and max(per_run) <= 1.5
