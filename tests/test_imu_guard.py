"""One bad IMU sample must not outweigh the stream (companion/nav/imu_guard.py).

Navigator level: a 40 s simulated flight ("paper", seed 3, vision off) with isolated timestamp outliers and value
spikes put in, scored on sensor time against the truth; the guard alone on hand-made streams (reboot, gap, crash);
and the service's MAVLink path in process, where the outputs' stamps and rates are what the autopilot sees.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from functools import lru_cache

import numpy as np
import pytest

from companion.adapters.mavlink_io import mavlink
from companion.nav import state as st
from companion.nav.config import FilterConfig, VisionConfig
from companion.nav.imu_guard import ImuGuard
from companion.nav.navigator import Estimate, Navigator
from companion.nav.rotation import dcm_to_euler
from companion.nav.types import ImuSample, NavState
from sitl.scenarios import SimRun, make_scenario, simulate
from sitl.trajectory import Trajectory
from tests.test_service import _gps_ins_service

G0 = 9.80665
T_END = 40.0
Stream = list[tuple[str, object, bool]]  # (kind, sample, real): real is False for what a test put in


@lru_cache(maxsize=2)
def _sim(trajectory: Trajectory | None = None) -> SimRun:
    sc = make_scenario("paper", duration_s=T_END)
    if trajectory is not None:
        sc.trajectory = trajectory
    return simulate(sc, seed=3, camera=False)


def _stream(sim: SimRun | None = None) -> Stream:
    sim = sim or _sim()
    ev = [((s.time_s, 0), ("imu", s, True)) for s in sim.imu] + [((t, 1), ("gps", f, True)) for t, f in sim.gps]
    ev.sort(key=lambda e: e[0])
    return [e for _, e in ev]


def _k(stream: Stream, t: float) -> int:
    """Index of the real IMU sample at time t."""
    return next(i for i, (kind, x, real) in enumerate(stream) if kind == "imu" and real and abs(x.time_s - t) < 1e-9)


def _insert_after(stream: Stream, t: float, item: ImuSample) -> Stream:
    k = _k(stream, t) + 1
    return [*stream[:k], ("imu", item, False), *stream[k:]]


@dataclasses.dataclass
class Run:
    nav: Navigator
    max_lead_s: float  # how far the filter ever was ahead of the latest real IMU sample
    errors: list[tuple[float, float, float]]  # (time, horizontal position error m, max |roll|,|pitch| error deg)

    def worst(self, t0: float, t1: float = math.inf) -> tuple[float, float]:
        e = [(p, a) for t, p, a in self.errors if t0 <= t < t1]
        assert e, "no estimates in the window"
        return max(p for p, _ in e), max(a for _, a in e)


def _errors(e: Estimate, sim: SimRun) -> tuple[float, float]:
    truth = sim.truth.nav_state(e.time_s)
    dx = st.error(NavState(e.time_s, e.lat_rad, e.lon_rad, e.alt_m, e.vel_n_mps, e.C_b_n), truth)
    d_rp = np.degrees(np.abs(np.asarray(e.euler_rad[:2]) - np.array(dcm_to_euler(truth.C_b_n)[:2])))
    return float(np.linalg.norm(dx[st.POS][:2])), float(d_rp.max())


def _run(stream: Stream, sim: SimRun | None = None) -> Run:
    sim = sim or _sim()
    nav = Navigator(FilterConfig(vision=VisionConfig(enabled=False)))
    latest, lead, errors = -math.inf, 0.0, []
    for kind, x, real in stream:
        if kind == "gps":
            nav.gps(x)
            continue
        advanced = nav.imu(x)
        if real:
            latest = max(latest, x.time_s)
        if nav.filter is not None:
            lead = max(lead, nav.filter.time_s - latest)
        if advanced and real and round(x.time_s * 100) % 10 == 0 and nav.filter.time_s <= T_END:
            errors.append((x.time_s, *_errors(nav.estimate(), sim)))
    return Run(nav, lead, errors)


@lru_cache(maxsize=1)
def _clean() -> Run:
    return _run(_stream())


def _assert_same(a: Navigator, b: Navigator) -> None:
    ea, eb = a.estimate(), b.estimate()
    for name in Estimate.__dataclass_fields__:
        assert np.array_equal(np.asarray(getattr(ea, name)), np.asarray(getattr(eb, name))), name
    assert np.array_equal(a.filter.P, b.filter.P)


def _spike(s: ImuSample, n_axes: int = 3) -> ImuSample:
    """The sample's interval with 29.9 rad/s and 15.9 g on every axis: just inside the ingest's absurd limits."""
    dt = s.dt_s
    return ImuSample(s.time_s, dt, np.full(3, 29.9 * dt), np.full(3, 15.9 * G0 * dt), True)


# -- finding 3: timestamp outliers --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("offset_s", "t_inject"),
    [(0.9, 20.0), (30.0, 30.0), (-1.5, 30.0), (1e6, 20.0), (0.2, 20.0)],
    ids=["ahead_0.9s", "ahead_30s", "back_1.5s", "ahead_1e6s", "ahead_0.2s"],
)
def test_isolated_time_outlier_is_dropped_and_the_stream_kept(offset_s: float, t_inject: float) -> None:
    """One sample stamped off the stream (its values real) is dropped when the next one continues the stream:
    no real sample lost, nothing ever ahead of the stream, no reset, the estimate bit-identical to the clean run's.
    (It used to bridge a gap to its time and drop the real samples behind it as out of order, or reset.)"""
    s = _clean_sample(t_inject)
    run = _run(_insert_after(_stream(), t_inject, dataclasses.replace(s, time_s=t_inject + offset_s)))
    c = run.nav.counters
    assert run.max_lead_s == 0.0
    assert c["imu.out_of_order"] == c["imu.duplicate"] == c["imu.gap"] == 0
    assert c["filter.reset"] == 0 and c["gps.lost"] == 0
    _assert_same(run.nav, _clean().nav)
    assert c["imu.time_outlier"] == 1, dict(c)


def _clean_sample(t: float) -> ImuSample:
    return next(s for s in _sim().imu if abs(s.time_s - t) < 1e-9)


def test_one_outlier_per_second_costs_nothing() -> None:
    """One sample +0.9 s ahead every second for 16 s (it used to drop 1,440 of the 1,600 real samples, lose GPS
    and leave 53 m of position error)."""
    stream = _stream()
    for k in range(16):
        t = 10.0 + k
        stream = _insert_after(stream, t, dataclasses.replace(_clean_sample(t), time_s=t + 0.9))
    run = _run(stream)
    c = run.nav.counters
    assert run.max_lead_s == 0.0 and c["imu.out_of_order"] == 0 and c["gps.lost"] == 0
    _assert_same(run.nav, _clean().nav)
    assert c["imu.time_outlier"] == 16


def test_consistent_jumps_are_still_a_gap_and_a_reboot() -> None:
    """What the look-ahead must not take for outliers: the IMU silent for 0.9 s, then consistent (a gap, bridged),
    and the clock restarting near zero and staying consistent (a reboot: reset, re-initialized)."""
    gap = [e for e in _stream() if not (e[0] == "imu" and 20.0 < e[1].time_s < 20.9 - 1e-9)]
    run = _run(gap)
    c = run.nav.counters
    assert c["imu.gap"] == 1 and c["imu.time_outlier"] == 0 and c["filter.reset"] == 0
    assert any("IMU gap 0.90 s" in ev for ev in run.nav.events)
    pos, att = run.worst(22.0)
    assert pos < 6.0 and att < 1.0

    shift = 15.0
    k = _k(_stream(), 20.0) + 1
    stream = _stream()
    rebooted = stream[:k] + [(kind, dataclasses.replace(x, time_s=x.time_s - shift), r) for kind, x, r in stream[k:]]
    nav = _run(rebooted).nav
    c = nav.counters
    assert c["imu.time_backward"] == 1 and c["filter.reset"] == 1 and c["filter.initialized"] == 2
    assert c["imu.time_outlier"] == 0 and c["imu.out_of_order"] == 0
    assert nav.estimate().time_s == pytest.approx(T_END - shift)


def test_guard_reboot_and_gap_cost_lookahead_samples_only() -> None:
    """The guard alone: the start of the stream and a jump are integrated LOOKAHEAD samples after them, in order,
    nothing dropped."""
    c: Counter[str] = Counter()
    g = ImuGuard(c, backward_s=1.0, gap_s=0.5)
    dth, dv = [0.0, 0.0, 0.0], [0.0, 0.0, -0.098]

    def s(t: float) -> ImuSample:
        return ImuSample(t, 0.01, np.array(dth), np.array(dv), True)

    def push(t: float) -> list[float]:
        return [x.time_s for x in g.push(s(t), dth, dv)]

    for start in (5.0, 5.93, 0.005):  # the first samples; a gap of 0.9 s; the clock back near zero (reboot)
        times = [start + 0.01 * k for k in range(ImuGuard.LOOKAHEAD + 2)]
        out = [push(t) for t in times]
        assert out[: ImuGuard.LOOKAHEAD] == [[]] * ImuGuard.LOOKAHEAD
        assert out[ImuGuard.LOOKAHEAD] == times[: ImuGuard.LOOKAHEAD + 1] and out[-1] == [times[-1]]
    assert sum(c.values()) == 0 and g.held == 0


# -- finding 4: value spikes --------------------------------------------------------------------------------------
@pytest.mark.parametrize("length", [1, 2], ids=["one_sample", "two_samples"])
def test_in_range_spike_is_dropped_and_the_estimate_stays_accurate(length: int) -> None:
    """15.9 g and 29.9 rad/s on every axis for one (two) samples, replacing real ones: dropped as imu.spike, the
    attitude and position stay within the clean run's bounds (it used to leave ~20° of roll/pitch error for tens of
    seconds, 53 m of position error and repeated GPS gate-timeout resets)."""
    t0 = 20.0
    hit = {round((t0 + 0.01 * j) * 100) for j in range(length)}
    stream = [
        (kind, _spike(x) if kind == "imu" and round(x.time_s * 100) in hit else x, real) for kind, x, real in _stream()
    ]
    run = _run(stream)
    c = run.nav.counters
    pos, att = run.worst(t0)
    clean_pos, clean_att = _clean().worst(t0)
    assert att < max(2 * clean_att, 0.5) and pos < max(2 * clean_pos, 5.0), (pos, att, clean_pos, clean_att)
    assert c["gps_pos.fused_reset"] == c["gps_vel.fused_reset"] == c["filter.reset"] == c["gps.lost"] == 0
    assert c["imu.spike"] == length, dict(c)


def test_aggressive_manoeuvre_is_not_rejected(monkeypatch: pytest.MonkeyPatch) -> None:
    """A 66° coordinated bank rolled in over 0.3 s at 11 m/s (roll rate to ~15 rad/s, angular acceleration ~300
    rad/s², a racing quad's) and a 2 rad/s turn: nothing held back as a spike; the solution is bit-identical to
    the one with the plausibility test switched off."""
    traj = Trajectory(name="snap", duration_s=T_END, turn_rate_rps=2.0, manoeuvre_s=(8.0, 3.0, 0.3))
    sim = _sim(traj)
    w = np.array([s.dtheta_b_rad / s.dt_s for s in sim.imu])
    assert np.abs(w).max() > 10.0 and np.abs(np.diff(w, axis=0)).max() * 100 > 200.0  # it is aggressive
    run = _run(_stream(sim), sim)
    assert run.nav.counters["imu.spike"] == run.nav.counters["imu.time_outlier"] == 0
    for limit in ("GYRO_FLOOR_RPS", "MAX_ANG_ACCEL_RPS2", "ACCEL_FLOOR_MPS2", "MAX_JERK_MPS3"):
        monkeypatch.setattr(ImuGuard, limit, math.inf)
    unlimited = _run(_stream(sim), sim)
    assert unlimited.nav.imu_guard._limits[0] == math.inf
    _assert_same(run.nav, unlimited.nav)


def test_guard_fast_path_is_the_general_path() -> None:
    """push() handles the common case inline; on a stream with every kind of event (outliers, spikes, a gap, a
    reboot, repeats) it must release, drop and learn exactly what the general path alone does."""
    sim = _sim()
    events = [s for s in sim.imu if s.time_s < 12.0]
    stream = list(events[:300])
    for s in events[300:600]:  # an outlier ahead, one back, a spike and a repeat every 0.5 s
        stream.append(s)
        j = round(s.time_s * 100) % 50
        if j == 1:
            stream.append(dataclasses.replace(s, time_s=s.time_s + 0.9))
        elif j == 11:
            stream.append(dataclasses.replace(s, time_s=s.time_s - 1.5))
        elif j == 21:  # on one channel, a different one each time
            axis = round(s.time_s * 2) % 6
            dth, dv = s.dtheta_b_rad.copy(), s.dvel_b_mps.copy()
            (dth if axis < 3 else dv)[axis % 3] += (29.9 if axis < 3 else 15.9 * G0) * s.dt_s
            stream[-1] = ImuSample(s.time_s, s.dt_s, dth, dv, True)
        elif j == 31:
            stream.append(s)
    stream += events[700:900]  # a gap of 1 s
    stream += [dataclasses.replace(s, time_s=s.time_s - 8.5) for s in events[900:]]  # a reboot

    def through(g: ImuGuard, push) -> list:
        out = []
        for s in stream:
            out.append([x.time_s for x in push(g, s, s.dtheta_b_rad.tolist(), s.dvel_b_mps.tolist())])
        return [out, g._t, g._dt, g._max_step_s, g._rates, g.held]

    ca: Counter[str] = Counter()
    cb: Counter[str] = Counter()
    fast = through(ImuGuard(ca, 1.0, 0.5), ImuGuard.push)
    general = through(ImuGuard(cb, 1.0, 0.5), ImuGuard._push)
    assert fast == general and ca == cb
    assert ca["imu.time_outlier"] == 12 and ca["imu.spike"] == 6, ca


def test_guard_sustained_rate_jump_is_released_not_dropped() -> None:
    """A real jump beyond the limits that persists (a crash, an impact): held LOOKAHEAD samples, then integrated."""
    c: Counter[str] = Counter()
    g = ImuGuard(c, backward_s=1.0, gap_s=0.5)
    out: list[list[float]] = []
    for k in range(1, 10):
        rate = 25.0 if k >= 5 else 0.0
        dth, dv = [rate * 0.01, 0.0, 0.0], [0.0, 0.0, -0.098]
        out.append([x.time_s for x in g.push(ImuSample(0.01 * k, 0.01, np.array(dth), np.array(dv)), dth, dv)])
    assert out[4:7] == [[], [], pytest.approx([0.05, 0.06, 0.07])] and out[7] == pytest.approx([0.08])
    assert sum(c.values()) == 0


# -- the service: what the autopilot sees --------------------------------------------------------------------------
def _service_run(outliers: dict[float, float], spikes: tuple[float, ...] = (), duration: float = 40.0):
    """RAW_IMU and GPS_RAW_INT through CompanionService.handle; outliers: {after the sample at t: its stamp}."""
    svc, conn, ap, sim = _gps_ins_service(duration)
    for t, kind, x in sim.events():
        if kind == 1:
            ap.feed_bytes(ap.gps(x))
            continue
        key = round(t, 6)
        ap.feed_bytes(ap.raw_imu(_spike(x) if key in spikes else x))
        if key in outliers:
            ap.feed_bytes(ap.raw_imu(x, t_us=round(outliers[key] * 1e6)))
    msgs = mavlink.MAVLink(None).parse_buffer(bytes(conn.sink.buf)) or []
    return svc, sim, msgs


def test_service_outputs_never_ahead_of_the_stream() -> None:
    """Through the MAVLink path: an outlier +0.9 s ahead every second, one +30 s ahead and one 1.5 s old, and a
    spike. ATTITUDE keeps its 50 Hz, every output is stamped at or before the latest real IMU time it follows,
    no reset, no GPS loss (it used to fall to ~5 Hz, lose GPS, send estimates stamped 30 s ahead and reset)."""
    outliers = {float(t): t + 0.9 for t in range(5, 21)} | {25.0: 55.0, 30.0: 28.5}
    svc, sim, msgs = _service_run(outliers, spikes=(33.0,))
    nc = svc.nav.counters
    att = [m.time_boot_ms * 1e-3 for m in msgs if m.get_type() == "ATTITUDE"]
    vpe = [m.usec * 1e-6 for m in msgs if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert max(att) <= 40.0 and max(vpe) <= 40.0 and att == sorted(att) and vpe == sorted(vpe)
    assert len([t for t in att if 5.0 <= t < 25.0]) == pytest.approx(50 * 20, rel=0.02)
    for m in msgs:
        if m.get_type() == "ATTITUDE" and m.time_boot_ms >= 10_000:
            truth = sim.truth.state([m.time_boot_ms * 1e-3]).euler_rad[0]
            assert abs(math.degrees(m.roll - truth[0])) < 1.0 and abs(math.degrees(m.pitch - truth[1])) < 1.0
    assert svc.nav.reset_counter == 0 and nc["gps.lost"] == 0 and nc["imu.out_of_order"] == 0
    assert nc["imu.time_outlier"] == len(outliers) and nc["imu.spike"] == 1
