"""GPS/INS on the real car drive (companion.analysis.validation.rtk), on shortened windows of ../shared/data/rtk_drive.

The bounds sit between what the documented geometry gives and what a wrong one gives, measured on these windows:
a wrong IMU mounting (none at all: outage-end errors of hundreds of metres; the 5.35° yaw misalignment left out:
heading − course over ground moves by 5°), a wrong RTK vertical-velocity sign (vertical errors ×3), a wrong IMU time
offset (with RTK-grade fixes: position residuals from 2.0 to 2.8 cm and velocity from 0.042 to 0.064–0.074 m/s for
±0.125 s) and a gross lever-arm error (2 m: metres of error with RTK-grade fixes). The true IMU→antenna lever arm
is 5 cm, which these data cannot resolve (see the README section); its value is checked directly.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from companion.analysis.data import rtk_drive
from companion.analysis.validation import rtk
from companion.nav.rotation import euler_to_dcm

from .conftest import shared_data

WINDOW_S = 180.0  # two outages: (90, 105] and (150, 165]
GEOMETRY = rtk.DriveGeometry()
# RTK-grade fixes (4 Hz, 2 cm, 5 cm/s, no outage): timing and lever-arm errors stand out of the noise.
RTK_GRADE = rtk.GpsDegradation(
    rate_hz=4.0, sigma_pos_ne_m=0.02, sigma_pos_d_m=0.04, sigma_vel_mps=0.05, first_outage_s=1e9
)


@pytest.fixture(scope="module")
def logs() -> tuple[rtk_drive.ImuLog, rtk_drive.PosLog]:
    imu = rtk_drive.load_imu(shared_data("rtk_drive", "imu_1934.csv"))
    pos = rtk_drive.load_pos(shared_data("rtk_drive", "gnss_1934_sf.pos"))
    return imu, pos


def _ours(
    logs: tuple[rtk_drive.ImuLog, rtk_drive.PosLog],
    geometry: rtk.DriveGeometry = GEOMETRY,
    pos: rtk_drive.PosLog | None = None,
    degradation: rtk.GpsDegradation | None = None,
    duration_s: float = WINDOW_S,
) -> tuple[dict, rtk.Errors, rtk.InitialState]:
    imu, pos0 = logs
    inp = rtk.build_inputs(imu, pos0 if pos is None else pos, geometry, degradation, seed=0, duration_s=duration_s)
    cfg = rtk.load_filter_config(rtk.DEFAULT_CONFIG, geometry.lever_arm_b_m)
    if degradation is RTK_GRADE:
        cfg.gps.min_sigma_pos_m = 0.01  # let the filter believe the 2 cm
        cfg.gps.min_sigma_vel_mps = 0.01
    with rtk.single_threaded_blas():
        track, init = rtk.run_ours(inp, cfg)
    return rtk.evaluate(track, inp, init.nav.time_s + rtk.SETTLE_S), rtk.track_errors(track, inp), init


def _aided_rms(err: rtk.Errors, init: rtk.InitialState) -> tuple[float, float]:
    """Horizontal position [m] and velocity [m/s] RMS against RTK after the settling time."""
    w = err.t_s > init.nav.time_s + rtk.SETTLE_S
    p = np.hypot(err.pos_n_m[w, 0], err.pos_n_m[w, 1])
    v = np.hypot(err.vel_n_mps[w, 0], err.vel_n_mps[w, 1])
    return float(np.sqrt(np.mean(p**2))), float(np.sqrt(np.mean(v**2)))


# -- conventions and the adapter (no filter) -----------------------------------------------------------------
def test_geometry_levels_the_parked_car_and_the_lever_arm(logs) -> None:
    imu, pos = logs
    g = GEOMETRY
    np.testing.assert_allclose(g.lever_arm_b_m, [0.0, -0.05, 0.0], atol=1e-12)  # antenna − IMU, body FRD
    assert g.imu_time_offset_s == -0.125  # the stamps lag: t = stamp − 0.125 s
    checks = rtk.data_checks(imu, pos, g)
    # The author's convention (Euler triples added) levels the parked car ...
    assert abs(checks["parked_pitch_deg"]) < 0.5 and abs(checks["parked_roll_deg"]) < 1.5
    assert checks["parked_specific_force_mps2"] == pytest.approx(9.93, abs=0.02)
    # ... a pitch misalignment of the wrong sign, or composing the two rotations, would not.
    flipped = dataclasses.replace(g, imu_misalign_rpy_deg=(0.0, 6.79, 5.35))
    assert abs(rtk.data_checks(imu, pos, flipped)["parked_pitch_deg"]) > 10.0
    d = np.radians
    C_composed = euler_to_dcm(d(180.0), 0.0, d(180.0)) @ euler_to_dcm(0.0, d(-6.79), d(5.35))
    composed = C_composed.T @ imu.accel_mps2[:3000].mean(axis=0)
    assert math.degrees(math.atan2(composed[0], math.hypot(composed[1], composed[2]))) < -10.0
    # Both filters get this lever arm.
    cfg = rtk.load_filter_config(rtk.DEFAULT_CONFIG, g.lever_arm_b_m)
    assert cfg.gps.lever_arm_b_m == (0.0, -0.05, 0.0) and not cfg.vision.enabled


def test_rtk_velocity_is_up_and_valid_before_its_stamp(logs) -> None:
    imu, pos = logs
    checks = rtk.data_checks(imu, pos, GEOMETRY)
    assert checks["rtk_velocity_valid_before_stamp_s"] == pytest.approx(rtk.RTK_VELOCITY_LAG_S)
    assert checks["rtk_vertical_velocity_corr_with_dh_dt"] > 0.95  # the loader's up → down is right
    wrong = dataclasses.replace(pos, vel_ned_mps=pos.vel_ned_mps * np.array([1.0, 1.0, -1.0]))
    assert rtk.data_checks(imu, wrong, GEOMETRY)["rtk_vertical_velocity_corr_with_dh_dt"] < -0.95


def test_degraded_gps_is_seeded_decimated_and_has_outages(logs) -> None:
    imu, pos = logs
    np.random.seed(1)  # the global generator must not matter
    a = rtk.build_inputs(imu, pos, seed=7)
    np.random.seed(2)
    b = rtk.build_inputs(imu, pos, seed=7)
    c = rtk.build_inputs(imu, pos, seed=8)
    short = rtk.build_inputs(imu, pos, seed=7, duration_s=WINDOW_S)
    assert [f.lat_rad for f in a.fixes] == [f.lat_rad for f in b.fixes]
    assert [f.lat_rad for f in a.fixes] != [f.lat_rad for f in c.fixes]
    assert [f.lat_rad for f in short.fixes] == [f.lat_rad for f in a.fixes[: len(short.fixes)]]  # same noise
    assert [(o.start_s, o.end_s) for o in short.outages] == [(90.0, 105.0), (150.0, 165.0)]
    assert len(a.outages) == 8
    t = np.array([f.time_s for f in a.fixes])
    assert set(np.round(np.diff(t), 6)) == {1.0, 16.0}  # 1 Hz, and 15 fixes withheld per outage
    for o in a.outages:
        assert not np.any((t > o.start_s) & (t <= o.end_s))
    # Noise against the RTK fixes: σ 1.5 m horizontal, 3 m vertical, 0.1 m/s.
    ref = a.reference
    row = {round(float(x), 3): k for k, x in enumerate(ref.t_s)}
    pairs = [(f, row[round(f.time_s, 3)]) for f in a.fixes if round(f.time_s, 3) in row]
    lat0, lon0, h0 = float(ref.lat_rad[0]), float(ref.lon_rad[0]), float(ref.alt_m[0])
    fx = np.array([[f.lat_rad, f.lon_rad, f.alt_m] for f, _ in pairs])
    k = np.array([j for _, j in pairs])
    r = rtk.ned_from(fx[:, 0], fx[:, 1], fx[:, 2], lat0, lon0, h0)
    r -= rtk.ned_from(ref.lat_rad[k], ref.lon_rad[k], ref.alt_m[k], lat0, lon0, h0)
    assert len(pairs) > 400
    np.testing.assert_allclose(r.std(axis=0), [1.5, 1.5, 3.0], rtol=0.15)
    dv = np.array([f.vel_n_mps for f, _ in pairs]) - ref.vel_n_mps[k]
    np.testing.assert_allclose(dv.std(axis=0), 0.1, rtol=0.15)
    # IMU in the body frame: gravity along +down while parked, time offset applied.
    assert short.accel_b_mps2[:300].mean(axis=0)[2] == pytest.approx(-9.93, abs=0.03)
    assert short.imu_t_s[0] == pytest.approx(imu.t_gpst_s[0] - pos.t_gpst_s[0] - 0.125, abs=1e-6)


# -- our filter on the drone-class GPS ----------------------------------------------------------------------
def test_ours_on_a_window_and_what_a_wrong_mounting_or_velocity_sign_does(logs) -> None:
    m, _, init = _ours(logs)
    assert 40.0 < init.nav.time_s < 46.0  # starts once the car moves faster than 3 m/s
    o = m["outage_end"]
    assert o["count"] == 2
    assert all(x["dead_reckoning_s"] == pytest.approx(15.0) for x in o["per_outage"])
    # Measured 4.2 m and 31 m (the second outage: the pitch gyro's bias while driving, see README).
    assert o["horizontal_max_m"] < 40.0 and o["horizontal_rms_m"] < 28.0
    assert o["vertical_max_m"] < 4.5
    assert m["velocity"]["vertical_rms_mps"] < 0.15
    assert abs(m["heading"]["minus_cog_mean_deg"]) < 2.5  # measured −1.6° (−0.4° over the whole drive)
    assert m["heading"]["epochs"] > 200

    # No mounting rotation at all: the IMU's x axis points backwards and the filter never recovers.
    none = dataclasses.replace(GEOMETRY, imu_rpy_deg=(0.0, 0.0, 0.0), imu_misalign_rpy_deg=(0.0, 0.0, 0.0))
    assert _ours(logs, none)[0]["outage_end"]["horizontal_max_m"] > 200.0
    # Without the 5.35° yaw misalignment (or with its sign flipped) the heading is off the course over ground.
    coarse = dataclasses.replace(GEOMETRY, imu_misalign_rpy_deg=(0.0, -6.79, 0.0))
    assert _ours(logs, coarse)[0]["heading"]["minus_cog_mean_deg"] > 3.0  # measured +3.7°
    yaw_flipped = dataclasses.replace(GEOMETRY, imu_misalign_rpy_deg=(0.0, -6.79, -5.35))
    assert _ours(logs, yaw_flipped)[0]["heading"]["minus_cog_mean_deg"] > 6.0  # measured +9.1°
    # RTK vertical velocity taken as down instead of up.
    _, pos = logs
    wrong = dataclasses.replace(pos, vel_ned_mps=pos.vel_ned_mps * np.array([1.0, 1.0, -1.0]))
    mw = _ours(logs, pos=wrong)[0]
    assert mw["outage_end"]["vertical_rms_m"] > 5.0 and mw["velocity"]["vertical_rms_mps"] > 0.2


def test_time_offset_and_lever_arm_with_rtk_grade_fixes(logs) -> None:
    """With 4 Hz, 2 cm fixes the documented 0.125 s IMU lag is a minimum of the residuals and a 2 m lever-arm
    error is an order of magnitude more error; the true 5 cm lever arm, and its sign, make no measurable difference."""
    _, err, init = _ours(logs, degradation=RTK_GRADE)
    pos_rms, vel_rms = _aided_rms(err, init)
    assert pos_rms < 0.024 and vel_rms < 0.055  # measured 1.96 cm, 0.042 m/s
    for off in (0.0, -0.25):  # ±0.125 s around the documented offset: measured 2.79 cm, 0.064–0.074 m/s
        e, i = _ours(logs, dataclasses.replace(GEOMETRY, imu_time_offset_s=off), degradation=RTK_GRADE)[1:]
        p, v = _aided_rms(e, i)
        assert p > 0.025 and v > 0.06
    wrong_lever = dataclasses.replace(GEOMETRY, antenna_offset_v_m=(2.0, -0.05, -0.65))
    e, i = _ours(logs, wrong_lever, degradation=RTK_GRADE)[1:]
    # Measured 0.35 m: the 2 cm fixes are gated against the wrong lever arm until the gate timeout resets the
    # position to them (before that reset existed the gate locked them out and the error grew past 0.5 m).
    assert _aided_rms(e, i)[0] > 10 * pos_rms


# -- the peer ------------------------------------------------------------------------------------------------
def test_pyins_runs_on_the_same_inputs(logs) -> None:
    pytest.importorskip("pyins")
    imu, pos = logs
    inp = rtk.build_inputs(imu, pos, seed=0, duration_s=110.0)  # one outage, (90, 105]
    cfg = rtk.load_filter_config(rtk.DEFAULT_CONFIG, GEOMETRY.lever_arm_b_m)
    with rtk.single_threaded_blas():
        ours, init = rtk.run_ours(inp, cfg)
        peer = rtk.run_pyins(inp, cfg, init)
    assert peer.t_s[0] == pytest.approx(init.nav.time_s)  # same initial state and time
    for arr in (peer.lat_rad, peer.lon_rad, peer.alt_m, peer.vel_n_mps, peer.C_b_n, peer.sd_pos_n_m, peer.sd_yaw_rad):
        assert np.all(np.isfinite(arr))
    t0 = init.nav.time_s + rtk.SETTLE_S
    mo, mp = rtk.evaluate(ours, inp, t0), rtk.evaluate(peer, inp, t0)
    assert mp["outage_end"]["count"] == 1
    h_ours, h_peer = mo["outage_end"]["horizontal_max_m"], mp["outage_end"]["horizontal_max_m"]
    assert h_peer < 15.0 and abs(h_peer - h_ours) < 0.5 * h_ours + 1.0  # measured 4.2 m for both
    assert mp["velocity"]["horizontal_rms_mps"] < 0.5 and mp["velocity"]["vertical_rms_mps"] < 0.2
    assert abs(mp["heading"]["minus_cog_mean_deg"]) < 10.0
    assert peer.run_time_s > 0.0 and ours.run_time_s > 0.0  # measured and reported, never asserted


# -- the command ---------------------------------------------------------------------------------------------
def test_command_writes_metrics_and_plots(tmp_path, capsys) -> None:
    shared_data("rtk_drive", "imu_1934.csv")
    assert rtk.main(["--out", str(tmp_path), "--duration", "110", "--no-peer"]) == 0
    out = capsys.readouterr().out
    assert "outage-end horizontal RMS" in out and "ours" in out and "pyins" not in out.split("\n")[1]
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["outages"] == [[90.0, 105.0]] and set(m["results"]) == {"ours"}
    assert m["geometry"]["lever_arm_b_m"] == [0.0, -0.05, 0.0]
    for name in ("map", "position_error", "velocity_error", "heading", "outage_errors"):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000


def test_command_bad_arguments(tmp_path, capsys) -> None:
    from companion.cli import main as cli_main

    assert rtk.main(["--out", str(tmp_path), "--duration", "-5"]) == 2
    assert rtk.main(["--out", str(tmp_path), "--data", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "--duration must be positive" in err and "not found" in err
    with pytest.raises(SystemExit) as e:
        rtk.main([])  # --out is required
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        cli_main(["validate", "rtk", "--help"])
    assert e.value.code == 0
    assert "--no-peer" in capsys.readouterr().out


@pytest.mark.slow
def test_whole_drive_ours_and_pyins(tmp_path) -> None:
    """The full run of the README's table (about 2 minutes here, pyins most of it)."""
    pytest.importorskip("pyins")
    shared_data("rtk_drive", "imu_1934.csv")
    assert rtk.main(["--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "metrics.json").read_text())["results"]
    for name in ("ours", "pyins"):
        o = r[name]["outage_end"]
        assert o["count"] == 8 and o["horizontal_rms_m"] < 16.0 and o["vertical_rms_m"] < 3.0  # 13.0 / 1.9 m
        assert r[name]["velocity"]["anees_vel"] < 6.0
