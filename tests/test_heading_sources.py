"""Heading without forward flight: the filter runs tilt only from the first fix, and its heading comes from a
vision keyframe pair or the Gaussian-sum yaw estimator (GSF); a slow log replays to tilt-only estimates and says so.

The multirotor motions are built here (the sitl trajectories are fixed-wing): a hover, and a hover that moves
sideways, both tilted, whose IMU and GPS the simulator derives exactly as for the named scenarios.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.nav.config import FilterConfig
from companion.nav.navigator import Navigator
from companion.nav.rotation import dcm_to_euler, wrap_pi
from companion.onboard.config import load_config
from companion.record.replay import Replayer, summary_lines
from sitl.mavlink_io import gps_raw_int, heartbeat, imu_message
from sitl.scenarios import SimRun, make_scenario, simulate
from sitl.trajectory import Trajectory, _window


@dataclass(frozen=True)
class Multirotor(Trajectory):
    """Constant attitude (a tilted hover: roll, pitch, yaw fixed) and a horizontal velocity of ``side_speed_mps``
    at ``motion_deg`` from north, switched on and off by the window ``manoeuvre_s`` (0 outside it), or constant
    when ``steady`` (a drift at that speed from t = 0)."""

    yaw0_rad: float = math.radians(-160.0)  # far from the placeholder 0 the filter starts with
    roll0_rad: float = math.radians(3.0)
    pitch0_rad: float = math.radians(-2.0)
    side_speed_mps: float = 4.0
    motion_deg: float = -70.0  # sideways: 90° from the nose
    steady: bool = False

    def euler_rad(self, t):
        one = np.ones_like(np.asarray(t))
        return np.stack([self.roll0_rad * one, self.pitch0_rad * one, self.yaw0_rad * one], axis=-1)

    def vel_n_mps(self, t):
        t = np.asarray(t)
        w = np.ones_like(t) if self.steady else _window(t, *self.manoeuvre_s)[0]
        chi, v = math.radians(self.motion_deg), self.side_speed_mps * w
        return np.stack([v * math.cos(chi), v * math.sin(chi), 0.0 * v], axis=-1)


def _sim(traj: Trajectory, seed: int, camera: bool = False) -> SimRun:
    sc = make_scenario("paper", duration_s=traj.duration_s)
    sc.trajectory = traj
    return simulate(sc, seed=seed, camera=camera)


def _errors_deg(nav: Navigator, run: SimRun) -> np.ndarray:
    e = nav.estimate()
    assert e is not None
    truth = dcm_to_euler(run.truth.nav_state(e.time_s).C_b_n)
    return np.degrees(np.abs(wrap_pi(np.asarray(e.euler_rad) - np.asarray(truth))))


def _fly(nav: Navigator, run: SimRun, every_s: float = 0.5) -> list[tuple[float, str, np.ndarray]]:
    """Feed the whole run; every ``every_s`` of sensor time once initialized: (t, heading source, |error| deg)."""
    out: list[tuple[float, str, np.ndarray]] = []
    next_t = 0.0
    for t, kind, item in run.events():
        (nav.imu, nav.gps, nav.frame)[kind](item)
        if kind == run.IMU and nav.initialized and t >= next_t:
            next_t = t + every_s
            source = nav.heading.source if hasattr(nav, "heading") else "n/a"  # (older navigators: no such state)
            out.append((t, source, _errors_deg(nav, run)))
    return out


@pytest.mark.parametrize("seed", [1, 2])
def test_gsf_turns_a_wrong_heading_right_on_a_sideways_manoeuvre(seed: int) -> None:
    """Hover, then 4 m/s sideways (the course 90° from the nose) and a stop, the truth 160° from the filter's
    placeholder heading, no camera: the heading stays unknown in the hover (no false convergence), the GSF gives
    it during the motion, and from 15 s after the speed passed 2 m/s on it is within 2° of the truth."""
    traj = Multirotor(name="sideways", duration_s=30.0, manoeuvre_s=(5.0, 10.0, 3.0))
    run = _sim(traj, seed)
    cfg = FilterConfig()
    cfg.vision.enabled = False
    nav = Navigator(cfg)
    log = _fly(nav, run)
    t_fast = next(t for t in np.arange(0.0, 30.0, 0.01) if np.hypot(*traj.vel_n_mps(np.array([t]))[0][:2]) > 2.0)
    late = [(t, float(err[2])) for t, _, err in log if t >= t_fast + 15.0]
    assert late and max(e for _, e in late) < 2.0, late
    assert all(src == "unknown" for t, src, _ in log if t < 5.0)  # hover: every model predicts the same
    known = [(t, err) for t, src, err in log if src == "from_gsf"]
    assert known, "the GSF never gave the heading"
    t_known = known[0][0]
    assert t_known < t_fast + 15.0
    assert nav.counters["heading.from_gsf"] == 1
    assert any(ev.startswith("heading from gsf") for ev in nav.events)


def test_gsf_alone_stays_uninformative_without_horizontal_acceleration() -> None:
    """The bank on a still vehicle: every model predicts the same velocity, the weights stay even, σ stays wide."""
    from companion.nav.yaw_gsf import YawGsf  # here: the module is new, the other tests run on older code too

    gsf = YawGsf()
    for _ in range(300):  # 30 s: 10 Hz of 0.1 s levelled increments, then a 1 Hz fix
        for _ in range(10):
            gsf.imu(0.0, 0.0, 0.0, 0.01)
        gsf.gps_velocity(np.zeros(2), 0.1)
    assert gsf.sd_rad > math.radians(60.0)
    np.testing.assert_allclose(gsf.w, 1.0 / gsf.cfg.models, rtol=1e-6)


def test_vision_pair_gives_the_heading_within_5_s() -> None:
    """The paper's flight with the course unused (heading.from_course off) and no GSF: the first keyframe pair
    solves the heading (counted, announced), within 2° of the truth then and for the 5 s after it."""
    traj = make_scenario("paper", duration_s=12.0).trajectory
    run = _sim(traj, seed=3, camera=True)
    cfg = FilterConfig()
    cfg.heading.from_course = False
    cfg.heading.gsf.enabled = False
    nav = Navigator(cfg)
    log = _fly(nav, run, every_s=0.25)
    assert log[0][1] == "unknown"
    aligned = [t for t, src, _ in log if src == "from_vision"]
    assert aligned and nav.counters["vision.heading_aligned"] == 1 and nav.counters["heading.from_vision"] == 1
    t_pair = aligned[0]
    within = [float(err[2]) for t, src, err in log if t_pair <= t <= t_pair + 5.0]
    assert within and max(within) < 2.0, within
    assert nav.counters["vision.fused"] > 0  # and vision then fuses as usual


def _hover_tilt(run: SimRun, yaw_prior_rad: float | None) -> tuple[list, float]:
    cfg = FilterConfig()
    cfg.vision.enabled = False
    if yaw_prior_rad is not None:  # the heading known from the start: the truth as a tight prior
        cfg.heading.from_prior, cfg.heading.prior_sd_rad = True, 0.01
    nav = Navigator(cfg)
    log: list[tuple[float, str, np.ndarray]] = []
    next_t = 0.0
    for t, kind, item in run.events():
        (nav.imu, nav.gps, nav.frame)[kind](item)
        if yaw_prior_rad is not None and nav.initialized:
            nav.yaw_prior(t, yaw_prior_rad)
        if kind == run.IMU and nav.initialized and t >= next_t:
            next_t = t + 0.1
            log.append((t, nav.heading.source, _errors_deg(nav, run)))
    return log, float(np.max([err[:2] for _, _, err in log]))


def test_tilt_only_from_the_first_fix_in_a_hover_is_as_good_as_with_the_heading() -> None:
    """A tilted hover (3° roll, −2° pitch, no speed at all) used to give no estimate at all. Now: estimates from
    the next fix on (the first one waits for 0.25 s of IMU to level on), the heading unknown throughout (not
    guessed), and roll and pitch as good as the same flight's with the heading known from the start (0.59° and
    0.49° at worst on this seed). With the paper's IMU (206°/h of gyro bias) the filter's tilt peaks at
    0.5–0.75° on seeds 4–9, the heading known or not: docs/heading.md."""
    traj = Multirotor(name="hover", duration_s=30.0, side_speed_mps=0.0)
    run = _sim(traj, seed=4)
    log, worst = _hover_tilt(run, None)
    assert log and log[0][0] <= run.gps[1][1].time_s + 0.1
    assert {src for _, src, _ in log} == {"unknown"}
    _, worst_known = _hover_tilt(run, traj.yaw0_rad)
    assert worst < worst_known + 0.15, (worst, worst_known)
    assert worst < 0.6, worst


def _hover_tlog(path: Path, seed: int = 5) -> SimRun:
    """A 30 s PX4 log (HEARTBEAT, HIGHRES_IMU at 100 Hz, GPS_RAW_INT at 1 Hz) of a steady 1.5 m/s drift."""
    traj = Multirotor(name="drift", duration_s=30.0, side_speed_mps=1.5, steady=True)
    run = _sim(traj, seed)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames: list[tuple[int, bytes]] = []
    for s in run.imu:
        us = round(s.time_s * 1e6)
        frames.append((us, imu_message(enc, "highres", us, s.dvel_b_mps / s.dt_s, s.dtheta_b_rad / s.dt_s).pack(enc)))
    for arrival, fix in run.gps:
        frames.append((round(arrival * 1e6), gps_raw_int(enc, round(fix.time_s * 1e6), fix).pack(enc)))
    for k in range(31):
        frames.append((k * 1_000_000, heartbeat(enc, "px4").pack(enc)))
    frames.sort(key=lambda f: f[0])
    with path.open("wb") as f:
        for us, b in frames:
            f.write(struct.pack(">Q", us) + b)
    return run


def test_slow_log_replays_to_tilt_only_estimates_and_says_why(tmp_path: Path) -> None:
    """A 30 s HIGHRES_IMU log at 1.5 m/s (below filter.init.min_speed_mps, and steady: nothing for the GSF) used
    to replay to 0 estimates with no word why. Now: estimates from within 15 s of the first fix (tilt only), and
    the summary says the heading stayed unknown and why; the MAVLink position outputs stayed held."""
    log = tmp_path / "hover.tlog"
    run = _hover_tlog(log)
    res = Replayer(load_config(None), progress=False).run(log)
    assert res.estimates
    first_fix_t = run.gps[0][1].time_s
    assert res.estimates[0][0] < first_fix_t + 15.0
    assert all(not e.heading_known for _, e in res.estimates)
    text = "\n".join(summary_lines(res, log))
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("heading:"))
    assert "unknown" in line and "tilt only" in line, line
    assert "no camera tracks" in line and "yaw estimator" in line and "ATTITUDE prior off" in line, line
    assert res.service.health()["heading"]["source"] == "unknown"


def test_service_holds_position_outputs_until_the_heading_is_known() -> None:
    """The sideways flight through the service (PX4: HIGHRES_IMU): while the heading is unknown no
    VISION_POSITION_ESTIMATE, VISION_SPEED_ESTIMATE or ODOMETRY goes out (counted as held), HEARTBEAT is STANDBY
    with custom_mode 0 (unknown); once the GSF gives the heading, a STATUSTEXT says so, the outputs flow, and
    HEARTBEAT carries custom_mode 2 (from_gsf), as health does."""
    from companion.nav.types import HEADING_SOURCES
    from companion.onboard.service import CompanionService

    from .test_service import _Conn

    traj = Multirotor(name="sideways", duration_s=30.0, manoeuvre_s=(5.0, 10.0, 3.0))
    run = _sim(traj, seed=1)
    cfg = load_config(None, imu_profile="paper")  # the IMU the simulation flies (HIGHRES_IMU: not quantized)
    cfg.filter.vision.enabled = False
    cfg.zenoh.enabled = False
    cfg.outputs.odometry = True
    conn = _Conn()
    svc = CompanionService(cfg, conn)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser, out = mavlink.MAVLink(None), []

    def sent() -> None:
        out.extend(parser.parse_buffer(bytes(conn.sink.buf)) or [])
        conn.sink.buf.clear()

    beats: list[tuple[float, int, int]] = []  # (sensor time, custom_mode, system_status)
    next_hb = 0.0
    for t, kind, item in run.events():
        if t >= next_hb:
            svc.handle(heartbeat(enc, "px4"))
            svc.heartbeat()
            sent()
            beats += [(t, m.custom_mode, m.system_status) for m in out if m.get_type() == "HEARTBEAT"]
            out = [m for m in out if m.get_type() != "HEARTBEAT"]
            next_hb += 1.0
        if kind == run.IMU:
            us = round(item.time_s * 1e6)
            msg = imu_message(enc, "highres", us, item.dvel_b_mps / item.dt_s, item.dtheta_b_rad / item.dt_s)
        elif kind == run.GPS:
            msg = gps_raw_int(enc, round(item.time_s * 1e6), item)
        else:
            continue
        for m in parser.parse_buffer(msg.pack(enc)) or []:
            svc.handle(m)
    sent()
    t_known = svc.nav.heading.since_s
    assert svc.nav.heading.source == "from_gsf" and 5.0 < t_known < 20.0
    positions = [m for m in out if m.get_type() in ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ODOMETRY")]
    assert positions and min(m.usec if hasattr(m, "usec") else m.time_usec for m in positions) >= t_known * 1e6
    assert {m.get_type() for m in positions} == {"VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ODOMETRY"}
    assert svc.counters["tx.held_heading"] > 0
    assert any(m.get_type() == "STATUSTEXT" and "heading from gsf" in m.text for m in out)
    unknown = HEADING_SOURCES.index("unknown")
    assert all(mode == unknown and status == mavlink.MAV_STATE_STANDBY for t, mode, status in beats if t < 5.0)
    assert beats[-1][1] == HEADING_SOURCES.index("from_gsf")
    h = svc.health()["heading"]
    assert h["source"] == "from_gsf" and h["sd_deg"] < 5.0 and h["outputs_held"] == svc.counters["tx.held_heading"]


def test_attitude_prior_is_opt_in_and_then_gives_the_heading() -> None:
    """The autopilot's ATTITUDE yaw: ignored by default (the heading stays unknown), taken with its configured σ
    when filter.heading.from_prior is on."""
    traj = Multirotor(name="hover", duration_s=4.0, side_speed_mps=0.0)
    run = _sim(traj, seed=6)
    for on in (False, True):
        cfg = FilterConfig()
        cfg.vision.enabled = False
        cfg.heading.from_prior = on
        nav = Navigator(cfg)
        for t, kind, item in run.events():
            (nav.imu, nav.gps, nav.frame)[kind](item)
            if nav.initialized:
                nav.yaw_prior(t, traj.yaw0_rad + 0.01)
        assert nav.heading.source == ("from_prior" if on else "unknown")
        if on:
            assert nav.counters["heading.from_prior"] == 1
            assert nav.heading.sd_rad == pytest.approx(cfg.heading.prior_sd_rad, rel=0.1)
            assert _errors_deg(nav, run)[2] < 1.0
    nav.yaw_prior(run.imu[-1].time_s, float("nan"))  # known already: nothing to take
    assert nav.counters["heading.prior_malformed"] == 0
