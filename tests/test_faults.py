"""Faults in the simulator (``companion-sitl --fault``), asserted end to end.

For each fault: the service stays up, flags it (a STATUSTEXT that reaches the simulator, and a health counter),
rejects what it must (the GPS jump is gated: every GPS position record of the jump says so), recovers within a
stated time and meets the accuracy bound afterwards, all scored against the simulator's truth by
``sitl.campaign`` / ``sitl.score``. Times are simulated (sensor) seconds; nothing is bounded in wall time.

CI flies ``sitl.campaign.QUICK``: one UDP flight with ten faults spaced apart at 4× (ideal camera tracks), and
a 3 s link drop over TCP (3×) and over a serial pty pair (3×), GPS/INS. The 60 s GPS outage with and without
vision, and the rendered-frames loop through the real tracker, are marked slow (``make test PYTEST_ARGS="-m
slow"``, or ``python -m sitl.campaign`` for the whole table). In process, without sockets: the faults on the
wire, the IMU-gap covariance and duplicated GPS fixes.
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.nav.config import FilterConfig
from companion.nav.navigator import Navigator
from sitl import campaign as cp
from sitl import mavlink_io as mio
from sitl import score as sc
from sitl.autopilot import MockAutopilot
from sitl.camera_stream import CameraStream
from sitl.faults import FAULT_DEFAULT_S, GPS_JUMP_M, Fault
from sitl.scenarios import make_scenario, simulate

mav2 = mio.mavlink

# After recovery, until the next fault (RMS): roll/pitch, yaw (with vision), horizontal position, velocity.
AFTER = {"att_deg": 0.5, "yaw_deg": 1.0, "pos_h_m": 3.0, "vel_mps": 0.3}
# Per kind: the STATUSTEXT must arrive within this many sim seconds of the fault's start, and the estimate must
# be back inside sitl.score.RECOVERY_BOUNDS within this many seconds of its end.
DETECT_S = {"gps_jump": 1.5, "imu_gap": 1.5, "duplicate": 1.0, "reorder": 1.0, "camera_blackout": 2.5,
            "zenoh_restart": 2.5, "imu_rate": 4.0, "gps_outage": 4.0, "link_drop": 4.0, "reboot": 1.0}  # fmt: skip
RECOVER_S = {"gps_jump": 1.0, "imu_gap": 1.0, "duplicate": 1.0, "reorder": 1.0, "camera_blackout": 3.0,
             "zenoh_restart": 3.0, "imu_rate": 1.0, "gps_outage": 2.0, "link_drop": 2.0, "reboot": 3.0}  # fmt: skip


# ---- helpers ---------------------------------------------------------------------------------------------------
class _Problems(list):
    def check(self, ok: bool, what: str) -> None:
        if not ok:
            self.append(what)

    def raise_if_any(self, rows: list[dict[str, Any]]) -> None:
        if self:
            pytest.fail("\n".join(self) + "\n\n" + cp.markdown(rows))


def _fly(run: cp.Run, tmp: Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]], list[dict[str, Any]]]:
    res = cp.fly(run, tmp)
    assert res["score"] is not None and res["health"] is not None, res
    assert res["sitl_rc"] == 0 and res["service_rc"] == 0 and res["service_up_at_end"], res
    assert not res["tracebacks"], res["tracebacks"]
    rows = cp.rows(res, tmp / "rec")
    print("\n" + cp.markdown(rows))
    return res, {f"{r['kind']}@{r['start_s']:g}": r for r in rows}, rows


def _common(p: _Problems, r: dict[str, Any], vision: bool, recover_s: float | None = None) -> None:
    """Flagged in time, recovered in time (``recover_s``, default :data:`RECOVER_S`), and the accuracy after."""
    name, kind = f"{r['kind']}@{r['start_s']:g}", r["kind"]
    bound = RECOVER_S[kind] if recover_s is None else recover_s
    p.check(r["detected_after_s"] is not None and r["detected_after_s"] <= DETECT_S[kind],
            f"{name}: flagged after {r['detected_after_s']} s (bound {DETECT_S[kind]} s)")  # fmt: skip
    rec = r["recovered_after_s"]
    p.check(rec is not None and rec <= bound, f"{name}: recovered after {rec} s (bound {bound} s)")
    a = r["after_rms"]
    if rec is None:
        return
    rp = max(a["roll"], a["pitch"])
    p.check(rp <= AFTER["att_deg"], f"{name}: roll/pitch RMS after {rp:.2f}°")
    p.check(not vision or a["yaw"] <= AFTER["yaw_deg"], f"{name}: yaw RMS after {a['yaw']:.2f}°")
    p.check(a["pos_h"] <= AFTER["pos_h_m"], f"{name}: horizontal position RMS after {a['pos_h']:.2f} m")
    p.check(a["vel"] <= AFTER["vel_mps"], f"{name}: velocity RMS after {a['vel']:.2f} m/s")


def _texts(score: dict[str, Any], pattern: str, after_s: float = 0.0) -> list[tuple[float, str]]:
    return [(s["t_s"], s["text"]) for s in score["statustext"] if s["t_s"] >= after_s and re.search(pattern, s["text"])]


def _gap_s(text: str) -> float:
    m = re.search(r"IMU gap ([0-9.]+) s", text)
    assert m, text
    return float(m.group(1))


# ---- end to end (CI) ---------------------------------------------------------------------------------------------
@pytest.mark.live
def test_ten_faults_in_one_udp_flight_with_vision(tmp_path: Path) -> None:
    run = cp.QUICK[0]
    res, rows, table = _fly(run, tmp_path)
    s, h = res["score"], res["health"]
    nav, svc = h["navigator"], h["service"]
    p = _Problems()
    assert set(rows) == {f"{f.split(':')[0]}@{float(f.split(':')[1]):g}" for f in run.faults}
    for r in rows.values():
        _common(p, r, vision=True)
    p.check(all(f["injected"] > 0 for f in s["faults"]), f"a fault did nothing: {s['faults']}")

    # GPS jump of 50 m: every position fix of the jump is gated (not fused), and the estimate does not follow it.
    j = rows["gps_jump@30.5"]
    g = j["gps_pos_in_window"]
    p.check(g["records"] == 3 and g["gated"] == 3 and g["fused"] == 0, f"gps_jump: GPS position records {g}")
    p.check(j["during_max"]["pos_h"] < 0.1 * GPS_JUMP_M, f"gps_jump: position moved {j['during_max']['pos_h']} m")
    p.check(nav.get("gps_pos.fused_reset", 0) == 0, "gps_jump: a jumped fix was force-fused after a gate timeout")
    # IMU gap 0.5 s: reported with its sensor-time length; the attitude stays within 1° across it.
    gaps = _texts(s, r"IMU gap", 40.3)
    p.check(bool(gaps) and abs(_gap_s(gaps[0][1]) - 0.51) < 0.015, f"imu_gap: {gaps[:1]}")
    dm = rows["imu_gap@40.3"]["during_max"]
    p.check(max(dm["roll"] or 0, dm["pitch"] or 0, dm["yaw"] or 0) < 1.0, f"imu_gap: {dm}")
    # Duplicated and reordered messages: dropped and counted (a duplicated GPS fix is not fused twice).
    p.check(nav["imu.duplicate"] >= 150 and nav.get("gps.duplicate", 0) == 2, "duplicate: counters")
    p.check(nav["imu.out_of_order"] >= 80, f"reorder: imu.out_of_order {nav['imu.out_of_order']}")
    # Camera blackout (empty track messages) and Zenoh peer restart: flagged, then vision is fused again.
    p.check(svc.get("vision.blind", 0) >= 1 and svc.get("tracks.silent", 0) >= 1 and svc.get("tracks.gap", 0) >= 1,
            "camera: vision.blind / tracks.silent / tracks.gap")  # fmt: skip
    for name, resumed in (("camera_blackout@62", r"vision fusing|camera tracks back"),
                          ("zenoh_restart@85", r"camera tracks resumed|vision fusing")):  # fmt: skip
        f = rows[name]
        back = _texts(s, resumed, f["start_s"] + f["duration_s"] - 0.5)
        p.check(bool(back) and back[0][0] <= f["start_s"] + f["duration_s"] + 3.0, f"{name}: not back: {back[:1]}")
    # IMU rate 20 Hz: flagged, and announced back when the rate returns.
    back = _texts(s, r"IMU rate back", 115.0)
    p.check(bool(back) and back[0][0] <= 118.0, f"imu_rate: {back[:1]}")
    # GPS outage (20 s, vision on): heading within 2°, GPS announced lost and regained.
    o = rows["gps_outage@125"]
    p.check(o["during_max"]["yaw"] <= 2.0, f"gps_outage: max |yaw| {o['during_max']['yaw']}°")
    p.check(o["pos_h_at_end_m"] is not None and o["pos_h_at_end_m"] < 40.0, f"gps_outage drift {o['pos_h_at_end_m']}")
    regained = _texts(s, r"GPS regained", 145.0)
    p.check(bool(regained) and regained[0][0] <= 146.5, f"gps_outage: {regained[:1]}")
    # UDP link drop 3 s: the sitl reopens from a new source port; the service reports the gap's sensor-time length.
    gaps = _texts(s, r"IMU gap", 160.0)
    p.check(bool(gaps) and abs(_gap_s(gaps[0][1]) - 3.0) < 0.1, f"link_drop: {gaps[:1]}")
    # Reboot: the filter resets (bias estimates kept) and the service asks for its streams again at once.
    p.check(nav["imu.time_backward"] == 1 and nav["filter.reset"] == 1 and nav["filter.initialized"] == 2, "reboot")
    p.check(s["imu"]["rate_hz"] == 100.0, f"reboot: IMU at {s['imu']['rate_hz']} Hz at the end (streams re-requested)")
    p.raise_if_any(table)


@pytest.mark.live
@pytest.mark.parametrize("name", ["tcp", "tcpin", "serial"])
def test_link_drop_and_reconnect(tmp_path: Path, name: str) -> None:
    """TCP with the simulator listening: the service sees EOF, counts link.lost and reconnects at its next
    once-a-second attempt (link.reopened). TCP with the service listening (``tcpin:``): it notices that its client
    left, listens afresh and takes the reconnecting simulator. Serial pty: the simulator closes and reopens its
    device; the service's side is just silent. All: the gap is reported with its sensor-time length and the
    estimate recovers from the first GPS fix after it."""
    run = next(r for r in cp.QUICK if r.name == name)
    res, rows, table = _fly(run, tmp_path)
    s, h = res["score"], res["health"]
    p = _Problems()
    r = rows["link_drop@25"]
    _common(p, r, vision=False)
    gaps = _texts(s, r"IMU gap", 25.0)
    p.check(len(gaps) == 1, f"IMU gaps reported: {gaps}")
    if gaps:
        gap = _gap_s(gaps[0][1])
        # The TCP reconnection waits for the service's once-a-second retry: up to about 1 s wall × speed-up more.
        hi = 3.0 + 2.0 * run.speedup if name == "tcp" else 3.1
        p.check(2.99 <= gap <= hi, f"gap {gap} s outside [3, {hi}]")
    svc = h["service"]
    if name in ("tcp", "tcpin"):
        # Every loss is followed by a reopen, but for the last one when the simulator ends the flight (tcpin: the
        # service listens afresh then too), unless the service is stopped before its loop sees that EOF. The drop
        # itself may take more than one cycle: a retry that lands while the simulator is coming back can connect
        # and lose the link again (a clean-clone run measured lost 3, reopened 2, reopen_failed 1 at load 1.3).
        lost, reopened = svc.get("link.lost", 0), svc.get("link.reopened", 0)
        ok = reopened >= 1 and lost - reopened in ((0, 1) if name == "tcp" else (0,)) and lost <= 4
        p.check(ok, f"link counters {svc}")
    if name == "tcp":
        p.check(bool(_texts(s, r"autopilot link up again", 25.0)), "no 'link up again' STATUSTEXT")
    p.check(s["received"].get("ATTITUDE", 0) >= 0.9 * 50 * (run.duration_s - 3.0 - 2.0), f"outputs {s['received']}")
    p.raise_if_any(table)


# ---- end to end (slow): the 60 s GPS outage, vision on and off; the real tracker ---------------------------------
@pytest.mark.live
@pytest.mark.slow
def test_60s_gps_outage_heading_with_vision_and_drift(tmp_path: Path) -> None:
    results = {}
    for run in (r for r in cp.FULL if r.name in ("outage_vision_s3", "outage_no_vision_s3")):
        _, rows, table = _fly(run, tmp_path / run.name)
        results[run.name] = rows["gps_outage@30"]
        p = _Problems()
        _common(p, rows["gps_outage@30"], vision=run.vision, recover_s=4.0)  # after 60 s: tens of metres off
        p.raise_if_any(table)
    v, nv = results["outage_vision_s3"], results["outage_no_vision_s3"]
    print(f"\n60 s GPS outage, horizontal drift at its end: vision on {v['pos_h_at_end_m']:.1f} m, "
          f"off {nv['pos_h_at_end_m']:.1f} m; max |yaw| with vision {v['during_max']['yaw']:.2f}°")  # fmt: skip
    assert v["during_max"]["yaw"] <= 2.0
    assert v["pos_h_at_end_m"] < nv["pos_h_at_end_m"]


@pytest.mark.live
@pytest.mark.slow
@pytest.mark.parametrize("name", ["frames", "outage_frames"])
def test_faults_through_the_real_tracker(tmp_path: Path, name: str) -> None:
    run = next(r for r in cp.FULL if r.name == name)
    _, rows, table = _fly(run, tmp_path)
    p = _Problems()
    for r in rows.values():
        _common(p, r, vision=True, recover_s=4.0 if r["kind"] == "gps_outage" else None)
        p.check(r["during_max"]["yaw"] <= 2.0, f"{r['kind']}: max |yaw| {r['during_max']['yaw']}°")
    p.raise_if_any(table)


# ---- in process: the faults on the wire ------------------------------------------------------------------------
class _Link:
    """A stand-in link (and Zenoh session) recording every write with the simulator's time; closable."""

    fd = None
    address = "capture"

    def __init__(self, log: list[tuple[str, float, Any]], clock: list[float]) -> None:
        self.mav = mav2.MAVLink(self, srcSystem=1, srcComponent=1)
        self.log, self.clock, self.closed = log, clock, False

    def write(self, buf: bytes) -> None:
        assert not self.closed
        self.log.append(("mav", self.clock[0], bytes(buf)))

    def recv_msg(self) -> None:
        return None

    def close(self) -> None:
        self.closed = True
        self.log.append(("closed", self.clock[0], None))

    def declare_publisher(self, key: str, **_: Any) -> Any:
        link = self

        class Pub:
            def put(self, payload: bytes) -> None:
                assert not link.closed
                link.log.append(("zenoh", link.clock[0], payload))

            def undeclare(self) -> None:
                pass

        return Pub()


def test_faults_on_the_wire_in_process() -> None:
    log: list[tuple[str, float, Any]] = []
    clock = [0.0]
    links, sessions = [_Link(log, clock)], [_Link(log, clock)]

    def reopen(opened: list[_Link]) -> _Link:
        opened.append(_Link(log, clock))
        return opened[-1]

    faults = [Fault.parse(f) for f in ("gps_jump:2.5:2", "imu_gap:4.3", "imu_rate:5:1", "camera_blackout:6:0.5",
                                       "zenoh_restart:6.6:0.5", "link_drop:7.3:0.5", "reboot:8.5")]  # fmt: skip
    scn = make_scenario("paper", duration_s=10.0)

    def cam(truth: Any) -> CameraStream:
        return CameraStream(sessions[0], scn, 5, truth, "tracks", "uavX", reopen=lambda: reopen(sessions))  # type: ignore[arg-type]

    ap = MockAutopilot(links[0], scn, 5, speedup=0, faults=faults, out=io.StringIO(), camera=cam,
                       reopen=lambda: reopen(links))  # fmt: skip
    ap.drain_s = 0.0
    real_epoch = ap._epoch

    def epoch(s: Any) -> None:
        clock[0] = s.time_s
        real_epoch(s)

    ap._epoch = epoch  # type: ignore[method-assign]
    score = ap.run()
    ap.camera.close()
    parser = mav2.MAVLink(None)
    msgs = [(t, m) for kind, t, b in log if kind == "mav" for m in [parser.parse_char(b)] if m is not None]
    imu = [(t, m) for t, m in msgs if m.get_type() == "RAW_IMU"]
    gps = [(t, m) for t, m in msgs if m.get_type() == "GPS_RAW_INT"]
    sim = simulate(scn, 5, camera=False)
    # gps_jump: the fixes at 3 and 4 s are 50 m off, with unchanged accuracies; the others are the true fixes.
    for t, g in gps:
        if t >= 8.5:
            break
        fix = next(f for a, f in sim.gps if a == pytest.approx(g.time_usec * 1e-6))
        d = np.hypot(*(np.array(sc_ned(g, fix))))
        assert (d == pytest.approx(GPS_JUMP_M, abs=0.05)) if 2.5 <= t < 4.5 else d < 0.02, (t, d)
        assert g.h_acc == 3700
    # imu_gap: no IMU message in [4.3, 4.8); imu_rate: 20 Hz in [5, 6) (default 50 Hz around it, no companion).
    t_imu = np.array([t for t, _ in imu])
    assert not np.any((t_imu >= 4.3) & (t_imu < 4.8)) and np.any((t_imu >= 4.2) & (t_imu < 4.3))
    assert np.all(np.diff(t_imu[(t_imu >= 5.0) & (t_imu < 6.0)]) == pytest.approx(0.05))
    assert np.all(np.diff(t_imu[(t_imu >= 3.0) & (t_imu < 4.3)]) == pytest.approx(0.02))
    # link_drop: the first link closed at 7.3 s, nothing written until a new one is opened at 7.8 s.
    closes = [t for kind, t, _ in log if kind == "closed"]
    assert closes[:2] == [6.6, 7.3]  # the Zenoh session (zenoh_restart), then the MAVLink link
    assert not any(7.3 <= t < 7.8 for kind, t, _ in log if kind == "mav")
    assert len(links) == 2 and len(sessions) == 2 and not links[-1].closed and not sessions[-1].closed
    # camera_blackout: empty track messages in [6, 6.5); zenoh_restart: no tracks in [6.6, 7.1), then again.
    from companion.adapters.tracks_codec import decode_tracks

    tracks = [(t, decode_tracks(b)) for kind, t, b in log if kind == "zenoh"]
    assert all((len(f.ids) == 0) == (6.0 <= t < 6.5) for t, f in tracks if t < 8.5), [len(f.ids) for _, f in tracks]
    assert not any(6.6 <= t < 7.1 for t, _ in tracks) and any(7.1 <= t < 7.3 for t, _ in tracks)
    # reboot: boot time and sequence numbers restart at 8.5 s; HEARTBEAT goes on.
    after = [(t, m) for t, m in msgs if t >= 8.5]
    assert after[0][1].get_seq() == 0
    assert next(m for _, m in after if m.get_type() == "RAW_IMU").time_usec < 20_000
    assert any(m.get_type() == "HEARTBEAT" for t, m in after)
    injected = {f["kind"]: f["injected"] for f in score["faults"]}
    assert injected == {"gps_jump": 2, "imu_gap": 25, "imu_rate": 20, "camera_blackout": 5, "zenoh_restart": 1,
                        "link_drop": 1, "reboot": 1}  # fmt: skip
    assert [e["event"].split()[0] for e in score["fault_log"]] == ["Zenoh", "Zenoh", "link", "link", "autopilot"]


def sc_ned(g: Any, fix: Any) -> tuple[float, float]:
    """North and east offset [m] of a GPS_RAW_INT from a true fix."""
    from companion.nav import earth

    n, e, _ = earth.ned_offset(math.radians(g.lat * 1e-7), math.radians(g.lon * 1e-7), g.alt * 1e-3,
                               fix.lat_rad, fix.lon_rad, fix.alt_m)  # fmt: skip
    return float(n), float(e)


def test_fault_kinds_defaults_and_old_names() -> None:
    assert Fault.parse("gps_outage") == Fault("gps_outage", 30.0, 60.0)
    assert Fault.parse("gps_jump:10") == Fault("gps_jump", 10.0, 3.0) and Fault("imu_gap").duration_s == 0.5
    assert Fault.parse("gps_nofix:31:3") == Fault("gps_outage", 31.0, 3.0)  # earlier names still work
    assert Fault.parse("time_jump:56").kind == "reboot" and Fault("time_jump", 5).duration_s == 0.0
    assert FAULT_DEFAULT_S["camera_blackout"] == 10.0 and FAULT_DEFAULT_S["imu_rate"] == 10.0
    with pytest.raises(ValueError):
        Fault.parse("gps_jump:1:2:3")


def test_fault_windows_recovery() -> None:
    t = np.arange(0.0, 30.0, 0.1)
    e = np.where((t >= 10.0) & (t < 14.0), 3.0, 0.1)  # bad from the fault's start until 4 s after it
    ser = {"roll": (t, e), "pitch": (t, 0 * e), "yaw": (t, 0 * e), "pos_h": (t, 0 * e), "vel": (t, 0 * e)}
    w = sc.fault_windows([{"kind": "x", "start_s": 10.0, "duration_s": 2.0}, {"kind": "y", "start_s": 20.0,
                          "duration_s": 1.0}], 29.9, ser, sc.RECOVERY_BOUNDS)  # fmt: skip
    assert w[0]["recovered_after_s"] == pytest.approx(2.0) and w[0]["window_end_s"] == 20.0
    assert w[0]["during_max"]["roll"] == 3.0 and w[0]["after_rms"]["roll"] == pytest.approx(0.1)
    assert w[1]["recovered_after_s"] == 0.0 and w[1]["estimate_gap_max_s"] == pytest.approx(0.1)
    bad_end = {**ser, "roll": (t, np.where(t > 25.0, 3.0, 0.1))}
    assert sc.fault_windows([{"start_s": 20.0, "duration_s": 1.0}], 29.9, bad_end, sc.RECOVERY_BOUNDS)[0][
        "recovered_after_s"] is None  # fmt: skip


# ---- in process: the navigator on an IMU gap and on duplicated GPS fixes ---------------------------------------
def _navigate(seed: int, gap: tuple[float, float] | None = None, dup_gps: bool = False) -> tuple[Navigator, list]:
    cfg = FilterConfig()
    cfg.imu.gyro_noise_rps_per_sqrt_hz, cfg.imu.accel_noise_mps2_per_sqrt_hz = 0.001, 0.0003  # paper-raw-imu
    cfg.vision.enabled = False
    sim = simulate(make_scenario("paper", duration_s=45.0), seed, camera=False)
    nav, out = Navigator(cfg), []
    for t, kind, item in sim.events():
        if gap is not None and gap[0] <= t < gap[0] + gap[1]:
            continue  # lost on the link: the first sample after the gap stands for all of it
        if kind == 0:
            # Scored where the filter reached t: after the gap the first samples wait for the IMU look-ahead.
            if nav.imu(item) and round(t * 100) % 10 == 0:
                e, tr = nav.estimate(), sim.truth.state([t])
                d_att = np.degrees((e.euler_rad - tr.euler_rad[0] + np.pi) % (2 * np.pi) - np.pi)
                out.append((t, max(abs(d_att[0]), abs(d_att[1])), float(np.degrees(e.sd_euler_rad[:2]).max())))
        elif kind == 1:
            nav.gps(item)
            if dup_gps:
                nav.gps(item)
    return nav, out


@pytest.mark.parametrize("seed", [6, 9])
def test_imu_gap_bridged_with_an_honest_covariance(seed: int) -> None:
    """A 3 s IMU gap is bridged by holding the first sample after it, whose gyro noise (0.01 rad/s per sample)
    then acts for 3 s: a tilt error of 1.7° (1σ); these seeds draw ≈ 4°. The covariance now carries that error
    (σ 1.74°) and its correlation with velocity, so the first GPS fix after the gap corrects the tilt. Before
    (``bridge_gap`` a no-op) the filter said σ 0.19°, gated 10 GPS velocity fixes, force-fused 2 after the gate
    timeout and took 11.7 s to get back below 1°."""
    nav, out = _navigate(seed, gap=(30.3, 3.0))
    a = np.array(out)
    after = a[a[:, 0] >= 33.3]
    assert after[0, 1] > 3.5  # the extrapolation error is there
    assert after[0, 2] > 1.5  # ... and the filter says so
    assert nav.counters["gps_vel.gated"] == 0 and nav.counters["gps_vel.fused_reset"] == 0
    assert after[after[:, 0] > 34.0][:, 1].max() < 1.0  # once the first GPS fix after the gap (34 s) is fused


def test_duplicated_gps_fix_is_not_fused_twice() -> None:
    nav, _ = _navigate(3, dup_gps=True)
    c = nav.counters
    assert c["gps.duplicate"] == c["gps.received"] // 2 and c["gps_pos.fused"] <= c["gps.received"] // 2
