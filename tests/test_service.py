"""The service's MAVLink pipeline in process: encoded frames in, ATTITUDE/VPE out, bad input counted."""

from __future__ import annotations

import dataclasses
import math
import random
from collections import Counter

import numpy as np
import pytest

from companion.adapters.mavlink_io import mavlink
from companion.onboard.config import load_config
from companion.onboard.service import CompanionService
from sitl.mavlink_io import gps_nofix, gps_raw_int, imu_message
from sitl.scenarios import make_scenario, simulate

from .fake_clock import HostClock


class _Sink:
    def __init__(self) -> None:
        self.buf = bytearray()

    def write(self, b: bytes) -> None:
        self.buf += b


class _Conn:
    """What the service needs of a pymavlink connection: an encoder that writes somewhere."""

    def __init__(self) -> None:
        self.sink = _Sink()
        self.mav = mavlink.MAVLink(self.sink, srcSystem=1, srcComponent=197)


class _Autopilot:
    """Encodes the simulator's samples as ArduPilot would and hands the parsed frames to the service."""

    def __init__(self, svc: CompanionService) -> None:
        self.svc = svc
        self.enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True

    def frame(self, m) -> bytes:
        return m.pack(self.enc)

    def feed_bytes(self, b: bytes) -> None:
        for msg in self.parser.parse_buffer(b) or []:
            self.svc.handle(msg)

    def raw_imu(self, s, t_us: int | None = None) -> bytes:
        t = round(s.time_s * 1e6) if t_us is None else t_us
        return self.frame(imu_message(self.enc, "raw", t, s.dvel_b_mps / s.dt_s, s.dtheta_b_rad / s.dt_s))

    def gps(self, fix, fix_type: int = 3) -> bytes:
        t = round(fix.time_s * 1e6)
        return self.frame(gps_raw_int(self.enc, t, fix) if fix_type >= 3 else gps_nofix(self.enc, t))

    def feed(self, kind: int, x) -> None:
        """One simulator event (``kind`` 0: an IMU sample, else a GPS fix) as its MAVLink frame."""
        self.feed_bytes(self.raw_imu(x) if kind == 0 else self.gps(x))


def _service(cfg=None) -> tuple[CompanionService, _Autopilot]:
    """A service (``cfg``, the defaults when None) over an in-memory link and the test autopilot feeding it."""
    svc = CompanionService(load_config(None) if cfg is None else cfg, _Conn())
    return svc, _Autopilot(svc)


def _paper(duration_s: float, seed: int):
    """The paper flight without its camera."""
    return simulate(make_scenario("paper", duration_s=duration_s), seed, camera=False)


def _gps_ins_service(duration: float):
    """A GPS/INS service (vision off) over an in-memory link, its test autopilot already heard (an ArduPilot
    HEARTBEAT), and the paper flight to feed it: (service, link, autopilot, simulation). The filter assumes the
    IMU the simulation flies (the paper's, through RAW_IMU's rounding)."""
    cfg = load_config(None, imu_profile="paper-raw-imu")
    cfg.filter.vision.enabled = False
    conn = _Conn()
    svc = CompanionService(cfg, conn)
    ap = _Autopilot(svc)
    sim = simulate(make_scenario("paper", duration_s=duration), 0, camera=False)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    ap.feed_bytes(ap.frame(hb))
    return svc, conn, ap, sim


def _run(faults: bool, duration: float = 40.0):
    svc, conn, ap, sim = _gps_ins_service(duration)
    ev = sim.events()
    rnd = random.Random(5)
    held = None
    for t, kind, x in ev:
        b = ap.raw_imu(x) if kind == 0 else ap.gps(x)
        if faults and kind == 0 and 10.0 <= t < 10.5:
            b = bytes(rnd.getrandbits(8) for _ in range(40)) + b  # random bytes before a good frame
        if faults and kind == 0 and 12.0 <= t < 12.2:
            bad = bytearray(b)
            bad[-1] ^= 0xFF  # CRC corrupted
            b = bytes(bad) + b
        if faults and kind == 0 and t == pytest.approx(14.0):
            ap.feed_bytes(
                ap.frame(mavlink.MAVLink_raw_imu_message(round(t * 1e6) + 1, 32000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
            )
        if faults and kind == 1 and 16.0 <= t < 18.5:
            b = ap.gps(x, fix_type=0)
        if faults and kind == 0 and 20.0 <= t < 20.1:
            b = b + b  # duplicated
        if faults and kind == 0 and 22.0 <= t < 22.1:  # swap each pair of IMU frames
            if held is None:
                held = b
                continue
            b, held = b + held, None
        ap.feed_bytes(b)
    out = mavlink.MAVLink(None)
    msgs = out.parse_buffer(bytes(conn.sink.buf)) or []
    return svc, sim, msgs


def _att_errors(sim, msgs, t_min: float = 20.0) -> np.ndarray:
    errs = []
    for m in msgs:
        if m.get_type() != "ATTITUDE" or m.time_boot_ms / 1e3 < t_min:
            continue
        s = sim.truth.state([m.time_boot_ms / 1e3])
        d = np.array([m.roll, m.pitch, m.yaw]) - s.euler_rad[0]
        d[2] = (d[2] + math.pi) % (2 * math.pi) - math.pi
        errs.append(np.degrees(d))
    return np.array(errs)


def test_outputs_rates_and_accuracy() -> None:
    _, sim, msgs = _run(faults=False)
    count = Counter(m.get_type() for m in msgs)
    dur = 40.0
    assert count["ATTITUDE"] == pytest.approx(50 * dur, rel=0.02)
    assert count["VISION_POSITION_ESTIMATE"] == pytest.approx(30 * (dur - 4.0), rel=0.05)  # origin after 3 s
    assert count["SET_GPS_GLOBAL_ORIGIN"] == 1
    rms = np.sqrt(np.mean(_att_errors(sim, msgs) ** 2, axis=0))
    assert rms[0] < 0.5 and rms[1] < 0.5
    vpe = [m for m in msgs if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert all(m.covariance[0] > 0 and m.covariance[20] > 0 for m in vpe)
    assert all(m.get_srcComponent() == 197 for m in msgs)


def test_bad_input_counted_not_fatal() -> None:
    svc, sim, msgs = _run(faults=True)
    c, nc = svc.counters, svc.nav.counters
    assert c["mavlink.bad_data"] > 0  # random bytes and CRC errors
    assert c["imu.absurd"] == 1
    assert c["gps.no_3d_fix"] >= 2
    assert nc["imu.duplicate"] >= 5
    assert nc["imu.out_of_order"] >= 1
    assert svc.nav.reset_counter == 0 and svc.nav.filter.healthy()
    rms = np.sqrt(np.mean(_att_errors(sim, msgs, 25.0) ** 2, axis=0))
    assert rms[0] < 0.5 and rms[1] < 0.5


def test_backward_time_jump_resets() -> None:
    svc, ap = _service()
    sim = _paper(12.0, 1)
    ev = sim.events()
    for _, kind, x in ev:
        ap.feed(kind, x)
    assert svc.nav.initialized
    # Reboot: boot time starts again near zero.
    for k, s in enumerate(sim.imu[:300]):
        ap.feed_bytes(ap.raw_imu(s, t_us=(k + 1) * 10_000))
    assert svc.nav.reset_counter == 1 and svc.nav.counters["imu.time_backward"] == 1
    texts = [
        m.text for m in mavlink.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) if m.get_type() == "STATUSTEXT"
    ]
    assert any("reset" in t for t in texts)


def test_timesync_answered_on_the_autopilot_clock() -> None:
    """TIMESYNC is answered in autopilot IMU time (what our outputs are stamped in), and only once IMU samples
    have given that clock: PX4 would otherwise shift every VISION_POSITION_ESTIMATE by its offset to our host."""
    svc = CompanionService(load_config(None), _Conn())
    ap = _Autopilot(svc)

    def replies() -> list:
        msgs = mavlink.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or []
        return [m for m in msgs if m.get_type() == "TIMESYNC"]

    ap.feed_bytes(ap.frame(mavlink.MAVLink_timesync_message(0, 123456789)))
    assert replies() == [] and svc.counters["timesync.no_clock"] == 1
    sim = _paper(2.0, 0)
    last_t = 0.0
    for t, kind, x in sim.events():
        if kind == 0:
            ap.feed_bytes(ap.raw_imu(x))
            last_t = t
    ap.feed_bytes(ap.frame(mavlink.MAVLink_timesync_message(0, 123456789)))
    (r,) = replies()
    # Fed as fast as possible: host time hardly moves while sensor time runs 2 s, so the newest sample sets the
    # offset and the answer is within the loop's time of the last IMU stamp.
    assert r.ts1 == 123456789 and abs(r.tc1 * 1e-9 - last_t) < 0.5, (r.tc1 * 1e-9, last_t)




def test_latency_counts_time_queued_before_the_service_reads(monkeypatch) -> None:
    """Health latency runs from a sample's own (autopilot) time to its output, through the least-delayed arrival's
    clock offset: two seconds of samples that waited in the socket (a service behind its input) read as up to 2 s,
    although each was sent the moment it was read; after an autopilot reboot the new clock starts afresh."""
    import companion.onboard.host_clock as host_clock_module
    import companion.onboard.service as service_module

    clock = HostClock()
    monkeypatch.setattr(service_module, "time", clock)
    monkeypatch.setattr(host_clock_module, "time", clock)
    cfg = load_config(None)
    cfg.filter.vision.enabled = False
    svc, ap = _service(cfg)
    boot_s = 1000.0  # host time of the autopilot's boot
    for t, kind, x in _paper(30.0, 0).events():
        arrival = 22.0 if 20.0 <= t < 22.0 else t  # sensor time 20–22 s read in one burst at 22 s
        clock.ns = round((boot_s + arrival + 0.0005) * 1e9)
        ap.feed(kind, x)
    assert max(svc.clock.latency_ms) == pytest.approx(2000.0, abs=25.0)  # the first queued ATTITUDE waited 2 s
    h = svc.health()
    assert h["processing_ms"]["p99"] == 0.0  # read → sent: no host time passes in this test
    assert h["latency_ms"]["median"] == pytest.approx(0.0, abs=0.01) and h["latency_ms"]["p99"] > 500.0
    # a reboot: boot time starts again near zero, 31 s later on the host
    svc.clock.latency_ms.clear()
    for t, kind, x in _paper(15.0, 1).events():
        clock.ns = round((boot_s + 31.0 + t + 0.0005) * 1e9)
        ap.feed(kind, x)
    assert svc.nav.reset_counter == 1 and len(svc.clock.latency_ms) > 100
    assert max(svc.clock.latency_ms) == pytest.approx(0.0, abs=0.01)


def test_gps_lost_and_regained_announced() -> None:
    svc, ap = _service()
    sim = _paper(25.0, 2)
    ev = sim.events()
    for t, kind, x in ev:
        if kind == 1 and 8.0 <= t < 14.0:
            ap.feed_bytes(ap.gps(x, fix_type=0))  # six seconds without a 3D fix
        else:
            ap.feed(kind, x)
    msgs = mavlink.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or []
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any("GPS lost" in t for t in texts) and any("GPS regained" in t for t in texts)
    assert svc.health()["aid_sources"]["gps_pos"]["fused"]


def test_odometry_by_config() -> None:
    cfg = load_config(None)
    cfg.outputs.odometry = True
    cfg.filter.vision.enabled = False
    svc, ap = _service(cfg)
    sim = _paper(8.0, 4)
    ev = sim.events()
    for _, kind, x in ev:
        ap.feed(kind, x)
    odo = [m for m in mavlink.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or [] if m.get_type() == "ODOMETRY"]
    assert len(odo) > 50
    m = odo[-1]
    # ArduPilot accepts only LOCAL_FRD with child BODY_FRD; PX4 wants VIO (never GPS_INS).
    assert m.frame_id == mavlink.MAV_FRAME_LOCAL_FRD and m.child_frame_id == mavlink.MAV_FRAME_BODY_FRD
    assert m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VIO
    assert abs(math.hypot(m.vx, m.vy) - 11.0) < 0.5  # body-frame velocity of the 11 m/s flight
    assert abs(sum(q * q for q in m.q) - 1.0) < 1e-6


def _fly_with_tracks(seed: int = 0, duration: float = 60.0, mutate=None):
    """The paper flight through the service with ideal tracks (the simulator's projections + 2 px noise)."""
    from companion.adapters.tracks_codec import encode_tracks

    cfg = load_config(None)
    cfg.zenoh.enabled = False
    svc, ap = _service(cfg)
    sc = make_scenario("paper", duration_s=duration)
    sim = simulate(sc, seed, camera=True)
    fx = sc.camera.fx_px
    for _, kind, x in sim.events():
        if kind == sim.FRAME:
            payload = encode_tracks(
                round(x.time_s * 1e6), x.ids, x.uv, sc.camera.pixel_sigma, fx, fx, x.seq, source="sim-ideal"
            )
            if mutate is not None:
                payload = mutate(x, payload)
            if payload is not None:
                svc.handle_tracks(payload)
        else:
            ap.feed_bytes(ap.raw_imu(x) if kind == sim.IMU else ap.gps(x))
    msgs = mavlink.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or []
    return svc, sim, msgs


def test_vision_in_the_service_makes_heading_observable() -> None:
    svc, sim, msgs = _fly_with_tracks()
    rms = np.sqrt(np.mean(_att_errors(sim, msgs, 20.0) ** 2, axis=0))
    assert svc.nav.counters["vision.fused"] > 30
    assert rms[2] <= 0.5, rms  # initialized from course over ground: the heading error starts small
    assert rms[0] < 0.3 and rms[1] < 0.3


def test_bad_track_messages_counted() -> None:
    def mutate(frame, payload):
        if frame.seq % 50 == 1:
            return b"\x00garbage\xff"
        if frame.seq % 50 == 2:
            from companion.adapters.tracks_codec import encode_tracks

            uv = frame.uv.copy()
            if len(uv):
                uv[0, 0] = float("nan")
            return encode_tracks(round(frame.time_s * 1e6), frame.ids, uv, 2.0, 879.0, 879.0, frame.seq)
        if frame.seq == 100:
            from companion.adapters.tracks_codec import encode_tracks

            return encode_tracks(round((frame.time_s + 30.0) * 1e6), frame.ids, frame.uv, 2.0, 879.0, 879.0, 0)
        return payload

    svc, _, _ = _fly_with_tracks(seed=1, duration=30.0, mutate=mutate)
    c = svc.counters
    assert c["tracks.decode"] >= 5 and c["tracks.nan"] >= 5 and c["tracks.time_far"] == 1
    assert svc.nav.counters["vision.fused"] > 10 and svc.nav.filter.healthy()


def test_time_offset_file_for_live_cameras(tmp_path) -> None:
    """The service publishes autopilot-boot-time − host-monotonic offset for the camera worker."""
    import json
    import time as _time

    cfg = load_config(None)
    cfg.time_offset_file = str(tmp_path / "run" / "time_offset.json")
    svc, ap = _service(cfg)
    sim = _paper(2.0, 0)
    boot0 = _time.monotonic()
    for s in sim.imu[:100]:
        # Send each sample when its boot time comes, as an autopilot would (boot started at boot0).
        while _time.monotonic() - boot0 < s.time_s:
            _time.sleep(0.0005)
        ap.feed_bytes(ap.raw_imu(s))
    svc.write_time_offset()
    d = json.loads((tmp_path / "run" / "time_offset.json").read_text())
    expected = -round(boot0 * 1e9)  # boot time = monotonic − boot0
    assert abs(d["offset_ns"] - expected) < 5e6  # within 5 ms: the least-delayed arrival
    assert d["source"] == "IMU" and d["updated_mono_ns"] > 0


def test_vision_position_estimates_at_least_20ms_apart_after_imu_holes() -> None:
    """EKF3 drops an external-nav sample < 20 ms after the previous one. Outputs go out on IMU epochs: after a hole
    in the IMU stream (copter SITL under load) a late VISION_POSITION_ESTIMATE was followed 10 ms later by the next
    one on the 30 Hz grid. Now they stay ≥ 20 ms apart, at about the asked rate."""
    _, conn, ap, sim = _gps_ins_service(40.0)
    for t, kind, x in sim.events():
        if kind == sim.IMU and t > 20.0 and round(t * 100) % 7 in (1, 2, 3):
            continue  # 40 ms holes every 70 ms
        ap.feed_bytes(ap.raw_imu(x) if kind == sim.IMU else ap.gps(x))
    msgs = mavlink.MAVLink(None).parse_buffer(bytes(conn.sink.buf)) or []
    us = np.array([m.usec for m in msgs if m.get_type() == "VISION_POSITION_ESTIMATE"])
    assert len(us) > 500
    assert np.min(np.diff(us)) >= 20_000
    assert np.mean(np.diff(us[us > 20_000_000])) < 40_000


def test_origin_change_bumps_reset_counter() -> None:
    """An autopilot origin arriving after ours moves every position: VISION_POSITION_ESTIMATE says so."""
    cfg = load_config(None)
    cfg.zenoh.enabled = False
    svc, ap = _service(cfg)
    sim = _paper(12.0, 3)
    for t, kind, x in sim.events():
        if kind == sim.GPS and 8.0 <= t < 8.01:
            ap.feed_bytes(ap.frame(mavlink.MAVLink_gps_global_origin_message(300010000, 1140010000, 60000, 0)))
        ap.feed_bytes(ap.raw_imu(x) if kind == sim.IMU else ap.gps(x))
    vpe = [m for m in mavlink.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or []
           if m.get_type() == "VISION_POSITION_ESTIMATE"]  # fmt: skip
    before = {m.reset_counter for m in vpe if m.usec < 8_000_000}
    after = {m.reset_counter for m in vpe if m.usec > 8_100_000}
    assert len(before) == 1 and after == {(min(before) + 1) & 0xFF}


def _vpe_counters(state_dir, duration_s: float = 12.0) -> list[int]:
    cfg = load_config(None)
    cfg.zenoh.enabled = False
    cfg.state_directory = str(state_dir)
    svc, ap = _service(cfg)
    for _, kind, x in simulate(make_scenario("paper", duration_s=duration_s), 3, camera=False).events():
        ap.feed(kind, x)
    return [m.reset_counter for m in mavlink.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or []
            if m.get_type() == "VISION_POSITION_ESTIMATE"]  # fmt: skip


def test_reset_counter_changes_across_a_restart(tmp_path) -> None:
    """A companion killed and started again (systemd Restart=) must not go on with the reset_counter the autopilot
    last saw: ArduPilot takes an unchanged counter to mean that positions and yaw continue, and would fuse the new
    process's jump. The counter goes on from the last one sent, kept in the state directory; a bad file is counted."""
    first = _vpe_counters(tmp_path)
    second = _vpe_counters(tmp_path)
    assert first and second
    assert second[0] != first[-1] and second[0] == (first[-1] + 1) & 0xFF
    (tmp_path / "vpe_reset_counter").write_text("garbage")
    cfg = load_config(None)
    cfg.zenoh.enabled = False
    cfg.state_directory = str(tmp_path)
    assert CompanionService(cfg, _Conn()).counters["reset_counter_file.bad"] == 1
    cfg.state_directory = str(tmp_path / ("x" * 300))  # a name the system refuses (ENAMETOOLONG): counted, no crash
    assert CompanionService(cfg, _Conn()).counters["reset_counter_file.bad"] == 1


def test_origin_out_of_range_is_counted_and_ignored() -> None:
    """A GPS_GLOBAL_ORIGIN outside the globe (int32 degE7 reaches ±214°) is counted, not adopted."""
    cfg = load_config(None)
    cfg.zenoh.enabled = False
    svc, ap = _service(cfg)
    ap.feed_bytes(ap.frame(mavlink.MAVLink_gps_global_origin_message(2_000_000_000, 1140010000, 60000, 0)))
    ap.feed_bytes(ap.frame(mavlink.MAVLink_gps_global_origin_message(300010000, -2_100_000_000, 60000, 0)))
    assert svc.origin is None and svc.counters["origin.invalid"] == 2
    ap.feed_bytes(ap.frame(mavlink.MAVLink_gps_global_origin_message(300010000, 1140010000, 60000, 0)))
    assert svc.origin is not None and svc.counters["origin.invalid"] == 2


def test_heartbeat_of_another_autopilot_does_not_take_over() -> None:
    """A second system's autopilot HEARTBEAT (component 1) while ours is heard is counted, not followed: it used to
    switch target_system, and with it the system id our outputs go out under. After ours is silent it is followed."""
    cfg = load_config(None)
    cfg.zenoh.enabled = False
    svc = CompanionService(cfg, _Conn())
    ours = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    hb = mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3)  # fixed wing, ArduPilot

    def feed(enc) -> None:
        for m in mavlink.MAVLink(None).parse_buffer(hb.pack(enc)) or []:
            svc.handle(m)

    feed(ours)
    assert svc.target_system == 1
    feed(other)
    assert svc.target_system == 1 and svc.counters["rx.other_autopilot"] == 1
    svc._target_hb_mono -= svc.OTHER_AUTOPILOT_AFTER_S + 1.0  # ours silent since
    feed(other)
    assert svc.target_system == 7 and svc.counters["rx.other_autopilot"] == 1


class _Loop:
    """What on_tracks_payload needs of the event loop: call_soon_threadsafe, run later by the test."""

    def __init__(self) -> None:
        self.calls: list = []

    def call_soon_threadsafe(self, fn, *args) -> None:
        self.calls.append((fn, args))


class _Rec:
    def __init__(self) -> None:
        self.tracks: list[int] = []
        self.control: list[dict] = []

    def tracks_in(self, payload: bytes) -> None:
        self.tracks.append(len(payload))

    def control_in(self, event: dict) -> None:
        self.control.append(event)

    def state(self) -> dict:
        return {"state": "recording"}


def _track_payload(n: int, t_us: int = 1_000_000) -> bytes:
    from companion.adapters.tracks_codec import encode_tracks

    uv = np.random.default_rng(1).uniform(-0.5, 0.5, (n, 2))
    return encode_tracks(t_us, np.arange(1, n + 1), uv, 1.0, 500.0, 500.0, 0, source="flood")


def test_tracks_decoded_on_the_zenoh_thread(monkeypatch) -> None:
    """The loop receives decoded, bounded frames: decoding runs in the thread that delivered the payload."""
    import threading

    import companion.onboard.tracks_in as service_mod

    cfg = load_config(None)
    svc = CompanionService(cfg, _Conn())
    loop = svc.loop = _Loop()
    decoders: list[int] = []
    real = service_mod.decode_tracks
    monkeypatch.setattr(service_mod, "decode_tracks", lambda *a: decoders.append(threading.get_ident()) or real(*a))
    zenoh_thread = threading.Thread(target=svc.on_tracks_payload, args=(_track_payload(50),))
    zenoh_thread.start()
    zenoh_thread.join()
    assert len(decoders) == 1 and decoders[0] != threading.get_ident()
    for fn, args in loop.calls:  # the loop's turn
        fn(*args)
    assert len(decoders) == 1  # not decoded again on the loop
    assert svc.counters["tracks.received"] == 1 and svc.nav.counters["frame.received"] == 1


def test_oversized_track_message_counted_dropped_not_recorded() -> None:
    cfg = load_config(None)
    svc = CompanionService(cfg, _Conn(), recorder=_Rec())
    svc.loop = loop = _Loop()
    # 100,000 tracks (refused by size), 1001 (under the size bound, over the count), 1000 (the cap: taken)
    for n in (100_000, 1001, 1000):
        svc.on_tracks_payload(_track_payload(n))
        while loop.calls:
            fn, args = loop.calls.pop(0)
            fn(*args)
    c = svc.counters
    assert (c["tracks.received"], c["tracks.too_many"], svc.nav.counters["frame.received"]) == (3, 2, 1)
    assert svc.rec.tracks == [len(_track_payload(1000))]  # only the one within the cap is recorded
    svc.handle_tracks(_track_payload(100_000))  # as replay hands over a recorded payload
    assert (c["tracks.received"], c["tracks.too_many"]) == (4, 3)
    assert svc.health()["service"]["tracks.too_many"] == 3


def _sent(conn: _Conn, since: int = 0) -> list:
    return mavlink.MAVLink(None).parse_buffer(bytes(conn.sink.buf[since:])) or []


def test_heartbeat_from_start_up_standby_until_usable_then_active() -> None:
    """A ground station sees the component before the filter is usable (STANDBY, no outputs), ACTIVE once it is,
    STANDBY again while the IMU is silent."""
    cfg = load_config(None)
    cfg.filter.vision.enabled = False
    conn = _Conn()
    svc = CompanionService(cfg, conn)
    svc.heartbeat()  # the link is open, no autopilot heard, no filter
    hb = [m for m in _sent(conn) if m.get_type() == "HEARTBEAT"]
    assert len(hb) == 1 and hb[0].system_status == mavlink.MAV_STATE_STANDBY
    assert hb[0].type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER and hb[0].get_srcComponent() == 197
    assert not [m for m in _sent(conn) if m.get_type() in ("ATTITUDE", "VISION_POSITION_ESTIMATE")]
    svc, _, _ = _run(faults=False, duration=30.0)
    est = svc.nav.estimate()
    assert svc.healthy() and math.degrees(float(est.sd_euler_rad[2])) > 5.0  # GPS alone: heading still loose
    n = len(svc.conn.sink.buf)
    svc.heartbeat()
    assert [m.system_status for m in _sent(svc.conn, n) if m.get_type() == "HEARTBEAT"] == [mavlink.MAV_STATE_STANDBY]
    tight = dataclasses.replace(est, sd_euler_rad=np.radians([0.5, 0.5, 2.0]))
    svc.nav.estimate = lambda: tight  # heading σ 2°: usable
    n = len(svc.conn.sink.buf)
    svc.heartbeat()
    assert [m.system_status for m in _sent(svc.conn, n) if m.get_type() == "HEARTBEAT"] == [mavlink.MAV_STATE_ACTIVE]
    svc.last_imu_host -= cfg.imu.timeout_s + 1.0  # the autopilot went quiet
    n = len(svc.conn.sink.buf)
    svc.heartbeat()
    assert [m.system_status for m in _sent(svc.conn, n) if m.get_type() == "HEARTBEAT"] == [mavlink.MAV_STATE_STANDBY]


def test_imu_silence_is_a_state_announced_once_per_episode() -> None:
    """No IMU (an autopilot battery swap): one STATUSTEXT per episode, health and STATUS= say it, and the systemd
    state stays healthy (the watchdog is fed: the loop is alive); "IMU back" when samples return."""
    import time

    svc, _, _ = _run(faults=False, duration=5.0)
    svc.cfg.zenoh.enabled = False  # ready once the autopilot is heard
    base = svc.last_imu_host
    n = len(svc.conn.sink.buf)
    for dt in (0.5, 3.0, 4.0, 12.0):
        svc.fault_watch.tick(base + dt)
    texts = [m.text for m in _sent(svc.conn, n) if m.get_type() == "STATUSTEXT"]
    assert texts == ["companion: no IMU for 3.0 s: autopilot off?"] and svc.counters["imu.stalled"] == 1
    ready, healthy, status = svc.systemd_state(base + 12.0)
    assert ready and healthy and status == "no IMU for 12 s: autopilot off? (no RAW_IMU)"
    svc.last_imu_host = base - 100.0  # silent for long (health reads the host clock)
    assert svc.health()["imu_silent_s"] > 100.0
    svc.last_imu_host = base + 20.0  # a sample again
    n = len(svc.conn.sink.buf)
    svc.fault_watch.tick(base + 20.1)
    svc.fault_watch.tick(base + 20.2)
    texts = [m.text for m in _sent(svc.conn, n) if m.get_type() == "STATUSTEXT"]
    assert texts == ["companion: IMU back after 20 s"]
    svc.last_imu_host = time.monotonic()
    assert svc.health()["imu_silent_s"] is None


def test_replay_takes_the_reset_counter_base_the_flight_recorded(tmp_path) -> None:
    """The flight's reset_counter goes on from the state directory's file (an input from the host): it is recorded,
    and a replay takes the recorded base instead of reading the replaying machine's file, so its
    VISION_POSITION_ESTIMATEs are the flight's bit for bit."""
    from companion.onboard.gcs import GroundStation

    (tmp_path / "vpe_reset_counter").write_text("16\n")
    cfg = load_config(None)
    cfg.state_directory = str(tmp_path)
    rec = _Rec()
    live = CompanionService(cfg, _Conn(), recorder=rec)
    assert live.reset_counter.base == 17 and rec.control == [{"op": "reset_counter_base", "value": 17}]
    (tmp_path / "vpe_reset_counter").write_text("200\n")  # the replaying machine's own file: never read
    replay = CompanionService(cfg, _Conn(), replay=True)
    assert replay.reset_counter.base == 0
    assert GroundStation.for_replay(cfg, replay).apply_recorded(rec.control[0])
    assert replay.reset_counter.base == 17
    assert not GroundStation.for_replay(cfg, replay).apply_recorded({"op": "reset_counter_base", "value": "x"})
