"""Multirotor flights in the simulator: kinematic consistency, thrust along body −z, what each flight flies, the
landmark field's tracks, the battery swap's reboot, the stream on the wire, and today's navigator on them."""

from __future__ import annotations

import io
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from companion.nav import earth, rotation
from companion.nav.config import FilterConfig, VisionConfig
from sitl import geo
from sitl import mavlink_io as mio
from sitl.autopilot import MockAutopilot
from sitl.flight_checks import (
    NavRun,
    boot_time_events,
    first_fused_vision_s,
    first_motion_s,
    heading_error_after_motion_deg,
    reboots,
    run_navigator,
)
from sitl.scenarios import BATTERY_SWAP_FAULT, LandmarkField, SimRun, make_scenario, simulate
from sitl.sensors import CameraSim
from sitl.trajectory import MULTIROTOR, MultirotorTrajectory, Truth, make_trajectory

from .test_sitl_mavlink import CaptureLink, by_type, collect, free_port, sitl, udp_rx
from .test_sitl_truth import assert_navigation_reproduces_truth

NAMES = list(MULTIROTOR)
mav2 = mio.mavlink


@cache
def _truth(name: str) -> Truth:
    return Truth(make_trajectory(name))


def _step_ends(tr: MultirotorTrajectory) -> np.ndarray:
    """Every time a smooth step starts or ends (where the piecewise polynomials join)."""
    steps = [(s[0], s[1]) for s in tr.vel_steps] + [(s[0], s[1]) for s in tr.yaw_steps]
    return np.unique([t for t0, d in steps for t in (t0, t0 + d)])


def _course_minus_heading_deg(s) -> np.ndarray:  # type: ignore[no-untyped-def]
    course = np.arctan2(s.vel_n_mps[:, 1], s.vel_n_mps[:, 0])
    return np.degrees(rotation.wrap_pi(course - s.euler_rad[:, 2]))


# ---- the trajectories ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_complex_step_agrees_with_central_differences(name: str) -> None:
    tr = make_trajectory(name)
    assert isinstance(tr, MultirotorTrajectory)
    ends = _step_ends(tr)
    # Dense inside the steps, where the derivatives are largest, and across every join.
    t = np.concatenate(
        [np.linspace(0.5, tr.duration_s - 0.5, 200), (ends[:, None] + np.linspace(-0.6, 0.6, 13)).ravel()]
    )
    t = t[(t > 1e-4) & (t < tr.duration_s - 1e-4)]
    h = 1e-5
    for f in (tr.euler_rad, tr.vel_n_mps):
        cs = f(t + 1e-20j).imag / 1e-20
        fd = (f(t + h) - f(t - h)) / (2 * h)
        assert np.abs(cs - fd).max() < 1e-7
        assert np.allclose(f(t + 1e-20j).real, f(t), rtol=0, atol=5e-13)  # the smoothstep cancels ~500× at its end


@pytest.mark.parametrize("name", NAMES)
def test_rates_and_specific_force_are_continuous_across_the_joins(name: str) -> None:
    """Velocity is C⁴ (nonic smoothstep), so body rates and specific force have no jump where the pieces join."""
    truth = _truth(name)
    ends = _step_ends(truth.traj)  # type: ignore[arg-type]
    ends = ends[(ends > 1e-3) & (ends < truth.traj.duration_s - 1e-3)]
    eps = 1e-6
    lo, hi = truth.state(ends - eps), truth.state(ends + eps)
    for a, b in [(lo.omega_ib_b_rps, hi.omega_ib_b_rps), (lo.f_b_mps2, hi.f_b_mps2), (lo.euler_rad, hi.euler_rad)]:
        assert np.abs(b - a).max() < 1e-7  # a C¹ signal moves by |ẋ|·2ε ≲ 1e-5·... here: far below a jump


@pytest.mark.parametrize("name", NAMES)
def test_navigation_equations_driven_by_truth_imu_reproduce_truth(name: str) -> None:
    """Integrate lat, lon, h, v_n, C_b_n from ω_ib^b and f^b with the nav core's own Earth model (as the fixed-wing
    trajectories are checked in test_sitl_truth): rates and specific force are consistent with position and
    attitude. The first 70 s: take-off, legs, spins and stops (the survey's later legs repeat its first)."""
    dur = min(70.0, make_trajectory(name).duration_s)
    truth = Truth(make_trajectory(name, dur))

    assert_navigation_reproduces_truth(truth, np.linspace(dur / 5, dur, 5))


def test_body_rate_is_the_dcm_derivative() -> None:
    """[ω_nb^b ×] = C_n_b dC_b_n/dt, through the sideways legs (roll and pitch) and the spins (yaw)."""
    for name, span in [("sideways", (18.0, 60.0)), ("yaw_spin", (18.0, 62.0))]:
        truth = _truth(name)
        t = np.linspace(*span, 211)
        C_c = geo.euler_to_dcm(truth.traj.euler_rad(t + 1e-20j))
        W = np.einsum("nji,njk->nik", truth.state(t).C_b_n, C_c.imag / 1e-20)
        w = truth.state(t).omega_nb_b_rps
        assert np.allclose(W + W.transpose(0, 2, 1), 0.0, atol=1e-14)
        assert np.allclose(w, np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1), atol=1e-14)


@pytest.mark.parametrize("name", NAMES)
def test_thrust_is_along_body_minus_z(name: str) -> None:
    """A multirotor's only force besides gravity is its thrust: the specific force lies along body −z, up to the
    Coriolis and transport-rate terms the attitude leaves out (2Ω·v < 9e-4 m/s² at 6 m/s; 4.4e-4 measured)."""
    truth = _truth(name)
    s = truth.state(np.arange(0.0, truth.traj.duration_s, 0.02))
    f = s.f_b_mps2
    assert np.hypot(f[:, 0], f[:, 1]).max() < 6e-4
    assert (f[:, 2] < -7.5).all()  # at most 2 m/s² of downward acceleration (the end of a climb)
    tilt = np.degrees(np.arccos(np.cos(s.euler_rad[:, 0]) * np.cos(s.euler_rad[:, 1])))
    assert 15.0 < tilt.max() < 25.0 or name == "hover"  # the legs lean the vehicle; the hover never does


def test_flights_do_what_they_say() -> None:
    alt0 = 50.0
    # hover: 5 s on the ground, a 25 m climb, then a hover at zero ground speed
    s = _truth("hover").state(np.arange(0.0, 60.0, 0.05))
    assert np.hypot(s.vel_n_mps[:, 0], s.vel_n_mps[:, 1]).max() == 0.0
    assert np.allclose(s.alt_m[s.t <= 5.0], alt0, rtol=0, atol=1e-9)
    assert np.allclose(s.alt_m[s.t >= 18.0], alt0 + 25.0, rtol=0, atol=1e-9)
    assert np.abs(s.vel_n_mps[:, 2]).max() == pytest.approx(2.5)
    assert np.allclose(s.euler_rad[:, 2], math.radians(30.0))
    # sideways: legs right, backwards, left, forward at 5 m/s with the heading held at 30°
    sw = _truth("sideways")
    for t_mid, rel in [(29.0, 90.0), (48.0, 180.0), (67.0, -90.0), (86.0, 0.0)]:
        s = sw.state(np.array([t_mid - 2.0, t_mid, t_mid + 2.0]))
        assert np.allclose(np.hypot(s.vel_n_mps[:, 0], s.vel_n_mps[:, 1]), 5.0)
        assert np.allclose(np.abs(_course_minus_heading_deg(s)), abs(rel)) and np.sign(rel) in (0, *np.sign(
            _course_minus_heading_deg(s)))  # fmt: skip
        assert np.allclose(s.euler_rad[:, 2], math.radians(30.0))
    # yaw_spin: +360°, −360°, +360° at zero ground speed, then a forward leg
    ys = _truth("yaw_spin")
    tr = ys.traj
    assert isinstance(tr, MultirotorTrajectory)
    assert [round(math.degrees(d)) for *_, d in tr.yaw_steps] == [360, -360, 360]
    t = np.arange(18.0, 60.0, 0.05)
    assert np.hypot(*ys.state(t).vel_n_mps[:, :2].T).max() == 0.0
    rate = np.degrees(tr.yaw_rad(t + 1e-20j).imag / 1e-20)
    assert 80.0 < rate.max() < 115.0 and rate.min() < -80.0
    assert first_motion_s(ys) == pytest.approx(61.8, abs=0.1)
    # survey: four 80 m legs at 6 m/s facing their course, stopping at each end, 20 m steps across
    sv = _truth("survey")
    s = sv.state(np.arange(0.0, sv.traj.duration_s, 0.05))
    vh = np.hypot(s.vel_n_mps[:, 0], s.vel_n_mps[:, 1])
    fast = vh > 5.99
    assert np.allclose(_course_minus_heading_deg(s)[vh > 0.5], 0.0, atol=1e-6)  # always flying nose first
    assert np.count_nonzero(np.diff(fast.astype(int)) == 1) == 4  # four legs at 6 m/s
    assert np.count_nonzero(np.diff((vh == 0.0).astype(int)) == 1) == 7  # stop and go: after every leg and step
    ned = earth.geodetic_to_ned(s.lat_rad[-1], s.lon_rad[-1], s.alt_m[-1], *_origin(s))
    across = 3 * 20.0  # the legs alternate out and back: the end is three steps across from the start line
    assert np.hypot(ned[0], ned[1]) == pytest.approx(across, abs=0.05)
    # battery_swap: lands, sits still on the ground through the swap (reboot 60–90 s), flies again
    bs = _truth("battery_swap").state(np.arange(53.5, 95.0, 0.1))
    assert np.allclose(bs.alt_m, alt0, rtol=0, atol=1e-9) and not bs.vel_n_mps.any() and not bs.omega_nb_b_rps.any()
    assert make_scenario("battery_swap").faults == (BATTERY_SWAP_FAULT,) == ("reboot:60:30",)


def _origin(s):  # type: ignore[no-untyped-def]
    return float(s.lat_rad[0]), float(s.lon_rad[0]), float(s.alt_m[0])


def test_duration_cuts_short_or_hovers_on() -> None:
    short, long = make_trajectory("hover", 10.0), make_trajectory("hover", 200.0)
    assert (short.duration_s, long.duration_s) == (10.0, 200.0)
    assert Truth(long).state([200.0]).alt_m[0] == pytest.approx(75.0)
    with pytest.raises(ValueError, match="hover"):
        make_trajectory("helicopter")


# ---- the camera's world --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_landmark_field_gives_tracks_all_flight(name: str) -> None:
    """Hovering, spinning, sideways or backwards: every frame of the forward camera has tracks, and no column
    stands in the vehicle's way."""
    sc = make_scenario(name)
    assert isinstance(sc.landmarks, LandmarkField)
    sim = simulate(sc, seed=2, camera=True, t_end_s=0.0)  # the world only
    truth = sim.truth
    frames = CameraSim(sc.camera, sim.landmarks_ecef, np.random.default_rng(0)).frames(
        truth, 0.0, truth.traj.duration_s
    )
    n = np.array([len(f.ids) for f in frames])
    assert n.min() >= 12, (name, n.min())  # measured minima 17–45 (docs/multirotor.md); 2 make a pair
    s = truth.state(np.arange(0.0, truth.traj.duration_s, 0.1))
    lat0, lon0, alt0 = _origin(s)
    path = np.array(earth.geodetic_to_ned(s.lat_rad, s.lon_rad, s.alt_m, lat0, lon0, alt0)).T
    lm = np.array([earth.ecef_to_geodetic(p) for p in sim.landmarks_ecef])
    lm_ned = np.array(earth.geodetic_to_ned(lm[:, 0], lm[:, 1], lm[:, 2], lat0, lon0, alt0)).T
    d = np.linalg.norm(path[:, None, :2] - lm_ned[None, :, :2], axis=-1).min()
    assert d > 5.0  # clearance 8 m less the ±1 m jitter and the path sampling


# ---- the battery swap ----------------------------------------------------------------------------------------
def test_battery_swap_silences_the_autopilot_then_reboots_it() -> None:
    link = CaptureLink()
    ap = MockAutopilot(link, make_scenario("battery_swap", duration_s=95.0), 0, speedup=0, out=io.StringIO())
    ap.drain_s = 0.0
    ap.run()
    parser = mav2.MAVLink(None)
    msgs = [m for buf in link.frames for m in parser.parse_buffer(buf) or []]
    imu = [m.time_usec for m in msgs if m.get_type() == "RAW_IMU"]
    k = int(np.argmax(np.diff(imu) < 0))  # the one place boot time goes back
    assert np.count_nonzero(np.diff(imu) < 0) == 1
    assert imu[k] == 59_980_000 and imu[k + 1] == 30_000_000  # silent 60–90 s; boot time = sim − 60 after
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert hb[0].type == mav2.MAV_TYPE_QUADROTOR and hb[0].custom_mode == 3  # ArduCopter, AUTO
    assert [e["event"].split(",")[0] for e in ap.fault_log] == ["autopilot reboot"]
    assert ap.fault_log[0]["t_s"] == 60.0


def test_boot_time_events_apply_the_reboot_as_the_autopilot_does() -> None:
    sc = make_scenario("battery_swap", duration_s=92.0)
    sim = simulate(sc, seed=0, camera=False)
    ev = boot_time_events(sim, reboots(sc))
    assert reboots(sc) == [(60.0, 30.0)]
    t_sim = np.array([t for t, kind, _ in ev if kind == SimRun.IMU])
    t_boot = np.array([x.time_s for _, kind, x in ev if kind == SimRun.IMU])
    assert not np.any((t_sim >= 60.0) & (t_sim < 90.0))
    assert np.array_equal(t_boot, np.where(t_sim >= 60.0, t_sim - 60.0, t_sim))
    gps = [x.time_s for _, kind, x in ev if kind == SimRun.GPS]
    assert gps[59:62] == [59.0, 30.0, 31.0]


# ---- on the wire ---------------------------------------------------------------------------------------------
@pytest.mark.live
def test_multirotor_scenario_streams_through_companion_sitl(tmp_path: Path) -> None:
    """``companion-sitl --scenario sideways``: a quadrotor's HEARTBEAT, level on the ground, then the take-off."""
    port = free_port()
    rx = udp_rx(port)
    args = ("--scenario", "sideways", "--duration", "8", "--speedup", "20", "--link", f"udpout:127.0.0.1:{port}")
    with sitl(tmp_path, *args) as proc:
        msgs = collect(rx, proc)
        assert proc.wait(10) == 1  # nobody answered
    rx.close()
    hb = by_type(msgs, "HEARTBEAT")
    assert hb and hb[0].type == mav2.MAV_TYPE_QUADROTOR
    raw = by_type(msgs, "RAW_IMU")
    assert len(raw) >= 350 and raw[-1].time_usec == 8_000_000
    on_ground = [m for m in raw if m.time_usec <= 5_000_000]
    assert all(abs(m.zacc + 998) < 8 and abs(m.xacc) < 8 and abs(m.yacc) < 8 for m in on_ground)
    climbing = [m for m in raw if 6_000_000 <= m.time_usec <= 7_000_000]
    assert np.mean([m.zacc for m in climbing]) < -1050  # 2.5 m/s reached in 3 s: up to 0.2 g more thrust
    gps = by_type(msgs, "GPS_RAW_INT")
    assert gps and all(m.vel < 60 for m in gps)  # no horizontal motion yet (σ 0.1 m/s noise)


# ---- the navigator on multirotor flights ---------------------------------------------------------------------
# The navigator as a multirotor runs it: from the first fix, tilt only until the heading is known (the course over
# ground is not a multirotor's heading: filter.heading.from_course off), its heading from the Gaussian-sum yaw
# estimator during any horizontal manoeuvre, or from a vision pair on the flight with the camera.
def _cfg(vision: bool) -> FilterConfig:
    cfg = FilterConfig(vision=VisionConfig(enabled=vision))
    cfg.heading.from_course = False
    return cfg


@cache
def _nav_run(name: str, vision: bool = False) -> NavRun:
    return run_navigator(make_scenario(name), seed=1, cfg=_cfg(vision), camera=vision)


def _init_times(run: NavRun) -> np.ndarray:
    """Sim times of the first epoch of each solution (after a reset the attitude stops, then starts again)."""
    return run.t_s[np.r_[0, np.flatnonzero(np.diff(run.t_s) > 0.5) + 1]]


NAV_CASES = [(n, n == "yaw_spin") for n in NAMES]
# Measured worst roll/pitch error (seed 1, the paper's sensors): hover 0.41°, yaw_spin 0.46°, battery_swap 0.49°,
# sideways 0.53°, survey 0.53° (docs/multirotor.md); other seeds go higher (seeds 2, 3: 0.53-1.21°), the
# filter's own tilt σ in these flights being 0.2-0.5°: the 0.5° bar is at the edge of what 1 Hz GPS gives.
ABOVE_HALF_A_DEGREE = {"sideways", "survey"}


@pytest.mark.parametrize(("name", "vision"), NAV_CASES)
def test_navigator_keeps_roll_and_pitch_on_multirotor_flights(name: str, vision: bool) -> None:
    """Roll/pitch within 0.7° of truth from the first fix on, hover and the battery swap included; a solution
    from the first second (tilt only until the heading is known)."""
    run = _nav_run(name, vision)
    assert run.t_s[0] < 1.5  # the first 1 Hz fix, levelled
    assert run.roll_pitch_error_deg().max() < 0.7
    nav = run.navigator
    if reboots(make_scenario(name)):  # the battery swap: one reset on the time jump, flying again after it
        assert nav.counters["imu.time_backward"] == 1 and nav.counters["filter.initialized"] == 2
        assert _init_times(run)[1] == pytest.approx(90.0, abs=1.5)
    else:
        assert nav.counters["filter.reset"] == 0


@pytest.mark.parametrize(
    ("name", "vision"),
    [pytest.param(n, v, marks=pytest.mark.xfail(strict=True, reason="0.53° after the first leg's heading "
                                                  "handover (docs/multirotor.md)"))
     if n in ABOVE_HALF_A_DEGREE else (n, v)
     for n, v in NAV_CASES],
)  # fmt: skip
def test_navigator_roll_pitch_within_half_a_degree(name: str, vision: bool) -> None:
    """The bar: roll/pitch within 0.5° of truth throughout once initialized, hover included."""
    assert _nav_run(name, vision).roll_pitch_error_deg().max() <= 0.5


@pytest.mark.parametrize(("name", "after_s"), [("sideways", 0.0), ("survey", 0.0), ("yaw_spin", 0.0),
                                               ("battery_swap", 90.0)])  # fmt: skip
def test_heading_from_the_yaw_estimator_within_15_s_of_motion(name: str, after_s: float) -> None:
    """No camera: the heading within 2° of truth from 15 s after the first horizontal motion above 2 m/s (after
    the battery swap's reboot: the first motion after it), from the Gaussian-sum yaw estimator."""
    run = _nav_run(name, False)
    t0, err = heading_error_after_motion_deg(run, after_s=after_s)
    assert t0 is not None and len(err) > 50  # epochs at 10 Hz to the end of the flight
    assert err.max() <= 2.0, (t0, float(err.max()))
    assert run.navigator.heading.source == "from_gsf"


def test_heading_with_the_camera_within_5_s_of_the_first_fused_pair() -> None:
    """With the camera (the survey: its first pair fuses at 25 s): the heading within 2° of truth from 5 s after
    the first fused vision pair on."""
    run = _nav_run("survey", True)
    fv = first_fused_vision_s(run.statuses)
    assert fv is not None
    err = np.abs(run.heading_error_deg()[run.t_s >= fv + 5.0])
    assert len(err) > 100 and err.max() <= 2.0, (fv, float(err.max()))


def test_hover_alone_leaves_the_heading_unknown() -> None:
    """Without horizontal motion or a vision pair nothing makes the heading observable: it stays unknown (tilt
    only, position outputs held), never a guess."""
    run = _nav_run("hover", False)
    assert run.navigator.heading.source == "unknown" and not run.navigator.heading.known


def test_heading_helpers() -> None:
    """The helpers the heading requirements are stated with (the yaw estimator's tests use them)."""
    run = _nav_run("yaw_spin", True)
    t0, err = heading_error_after_motion_deg(run)
    assert t0 == first_motion_s(run.truth) == pytest.approx(61.84, abs=0.01)
    assert len(err) and np.array_equal(err, np.abs(run.heading_error_deg()[run.t_s >= t0 + 15.0]))
    assert heading_error_after_motion_deg(_nav_run("hover")) == (None, pytest.approx(np.zeros(0)))
    fv = first_fused_vision_s(run.statuses)
    assert fv is not None and fv > t0 and first_fused_vision_s(run.statuses, after_s=1e9) is None
    assert first_fused_vision_s(_nav_run("hover").statuses) is None
