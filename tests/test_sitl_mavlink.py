"""companion-sitl as a MAVLink autopilot: the stream on the wire, command handling, scoring, faults, CLI errors.

Every process is started and stopped here and talks on 127.0.0.1 only.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import os
import select
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.nav import earth
from companion.nav.rotation import dcm_to_quat
from companion.nav.types import GpsFix
from sitl import mavlink_io as mio
from sitl import score as sc
from sitl.autopilot import MockAutopilot
from sitl.faults import Fault
from sitl.scenarios import make_scenario, sensor_streams, simulate
from sitl.trajectory import Truth, make_trajectory

from .e2e_util import free_port as _free_port
from .e2e_util import sitl_cmd

mavutil, mav2 = mio.mavutil, mio.mavlink
ROOT = Path(__file__).resolve().parents[1]


# ---- helpers -------------------------------------------------------------------------------------------------
def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    return _free_port(kind)


@contextlib.contextmanager
def sitl(tmp_path: Path, *args: str) -> Iterator[subprocess.Popen[str]]:
    """companion-sitl in the background; killed if the test leaves it running."""
    out = open(tmp_path / "sitl.out", "w+")  # noqa: SIM115 - closed below, after the process
    proc = subprocess.Popen(sitl_cmd(*args), stdout=out, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        out.close()


def udp_rx(port: int) -> Any:
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=1, source_component=197, dialect="ardupilotmega"
    )
    with contextlib.suppress(OSError):
        conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # bursts at ×20 must not be dropped
    return conn


def set_interval(conn: Any, msg_id: int, hz: float) -> None:
    conn.mav.command_long_send(1, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)


def request_origin(conn: Any) -> None:
    conn.mav.command_long_send(
        1, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, mav2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0
    )


def median_step_us(times: list[int]) -> float:
    return float(np.median(np.diff(times)))


def collect(conn: Any, proc: subprocess.Popen[str], on_msg: Any = None, timeout_s: float = 25.0) -> list[Any]:
    """Every message until the simulator exits (and the socket is drained)."""
    msgs: list[Any] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.05)
        if m is None:
            if proc.poll() is not None:
                break
            continue
        if m.get_type() == "BAD_DATA":
            continue
        msgs.append(m)
        if on_msg is not None:
            on_msg(m)
    return msgs


def by_type(msgs: list[Any], name: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == name]


def check_basic_stream(msgs: list[Any], imu_before: list[int]) -> None:
    hb = by_type(msgs, "HEARTBEAT")
    assert hb and all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in hb)
    assert hb[0].type == mav2.MAV_TYPE_FIXED_WING and hb[0].autopilot == mav2.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb[0].base_mode & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb[0].system_status == mav2.MAV_STATE_ACTIVE
    assert all(m.get_msgbuf()[0] == 0xFD for m in msgs)  # MAVLink 2 frames only
    st = by_type(msgs, "SYSTEM_TIME")
    assert len(st) >= 2 and {m.time_unix_usec - 1000 * m.time_boot_ms for m in st} == {mio.FAKE_EPOCH_US}
    assert median_step_us(imu_before) == 20000  # ArduPilot's default 50 Hz before any request
    raw = by_type(msgs, "RAW_IMU")
    assert all(abs(m.zacc + 998) < 8 and abs(m.xacc) < 8 and m.xmag == 0 for m in raw)  # level: −g in mG
    assert all(abs(m.xgyro) < 60 for m in raw)  # 1 mrad/s bias + 7 mrad/s noise
    gps = by_type(msgs, "GPS_RAW_INT")
    g = gps[0]  # the fix at t = 0, i.e. the scenario start (σ 3.7 m, 1 m, 0.1 m/s)
    assert g.time_usec == 0 and g.fix_type == 3 and g.satellites_visible == 12
    assert abs(g.lat - 30.0e7) < 1700 and abs(g.lon - 114.0e7) < 2000 and abs(g.alt - 50000) < 5000
    assert abs(g.vel - 1100) < 60 and abs(g.cog - 3000) < 300 and g.alt_ellipsoid == g.alt
    assert (g.eph, g.epv, g.h_acc, g.v_acc, g.vel_acc) == (370, 100, 3700, 1000, 100)
    assert [m.time_usec for m in gps[:3]] == [0, 1_000_000, 2_000_000]
    ss = by_type(msgs, "SIMSTATE")
    assert ss and abs(ss[0].lat - 30.0e7) < 100 and abs(math.degrees(ss[0].yaw) - 30.0) < 1e-4
    assert abs(ss[0].zacc + 9.79) < 0.01
    att = by_type(msgs, "ATTITUDE")
    assert att and all(abs(math.degrees(m.yaw) - 30.0) < 5.0 for m in att)  # truth + ≈1° autopilot error


# ---- (1) the stream ------------------------------------------------------------------------------------------
@pytest.mark.live
def test_udp_stream_rates_units_and_commands(tmp_path: Path) -> None:
    port = free_port()
    rx = udp_rx(port)
    before: list[int] = []
    after: list[int] = []
    state = {"asked": False, "acks": []}

    def on_msg(m: Any) -> None:
        if m.get_type() == "RAW_IMU":
            if not state["asked"]:
                before.append(m.time_usec)
                if m.time_usec >= 2_000_000:
                    set_interval(rx, mav2.MAVLINK_MSG_ID_RAW_IMU, 100.0)
                    request_origin(rx)
                    state["asked"] = True
            elif state["acks"]:
                after.append(m.time_usec)
        elif m.get_type() == "COMMAND_ACK":
            state["acks"].append(m)

    args = ("--scenario", "paper", "--duration", "6", "--speedup", "20", "--link", f"udpout:127.0.0.1:{port}")
    with sitl(tmp_path, *args) as proc:
        msgs = collect(rx, proc, on_msg)
        assert proc.wait(10) == 1  # nothing answered: "no estimate arrived"
    rx.close()
    check_basic_stream(msgs, before)
    acks = {m.command: m.result for m in state["acks"]}
    assert acks == {mav2.MAV_CMD_SET_MESSAGE_INTERVAL: 0, mav2.MAV_CMD_REQUEST_MESSAGE: 0}
    assert all(m.target_system == 1 and m.target_component == 197 for m in state["acks"])
    assert median_step_us(after) == 10000 and len(after) > 150
    span_s = (after[-1] - after[0]) * 1e-6
    assert (len(after) - 1) / span_s == pytest.approx(100.0, abs=0.5)  # measured in sim time
    (origin,) = by_type(msgs, "GPS_GLOBAL_ORIGIN")
    assert (origin.latitude, origin.longitude, origin.altitude) == (300000000, 1140000000, 50000)
    text = (tmp_path / "sitl.out").read_text()
    assert "SET_MESSAGE_INTERVAL RAW_IMU: 100 Hz" in text and "Traceback" not in text


@pytest.mark.live
def test_tcp_stream(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_STREAM)
    args = ("--duration", "4", "--speedup", "20", "--link", f"tcpin:127.0.0.1:{port}")
    with sitl(tmp_path, *args) as proc:
        rx = mavutil.mavlink_connection(
            f"tcp:127.0.0.1:{port}", source_system=1, source_component=197, retries=50, reconnect_delay=0.1
        )
        rx.mav.heartbeat_send(mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        msgs = collect(rx, proc)
        assert proc.wait(10) == 1
        rx.close()
    imu = [m.time_usec for m in by_type(msgs, "RAW_IMU")]
    check_basic_stream(msgs, imu)
    assert imu[0] == 20000 and len(imu) == 200  # the clock starts once the peer is connected: nothing lost


# ---- (2) scoring against truth -------------------------------------------------------------------------------
def _fake_companion(rx: Any, duration_s: float, yaw_offset_deg: float, origin_shift_m: float) -> Any:
    """Answers every other RAW_IMU with ATTITUDE / VISION_POSITION_ESTIMATE / VISION_SPEED_ESTIMATE = truth."""
    traj = make_trajectory("paper", duration_s)
    grid = Truth(traj).state(np.arange(round(duration_s * 100) + 1) / 100.0)
    lat0, lon0, alt0 = earth.ned_to_geodetic(np.array([origin_shift_m, 0.0, 0.0]), traj.lat0_rad, traj.lon0_rad, 50.0)
    e7 = mio.origin_e7(lat0, lon0, alt0)
    ned = np.asarray(earth.geodetic_to_ned(grid.lat_rad, grid.lon_rad, grid.alt_m, *mio.origin_rad(e7))).T
    state = {"n": 0, "origin_sent": False}

    def on_msg(m: Any) -> None:
        if m.get_type() != "RAW_IMU":
            return
        if origin_shift_m and not state["origin_sent"]:
            rx.mav.set_gps_global_origin_send(1, *e7)
            state["origin_sent"] = True
        state["n"] += 1
        if state["n"] % 2:
            return
        i = round(m.time_usec / 10000)
        r, p, y = grid.euler_rad[i]
        w = grid.omega_nb_b_rps[i]
        rx.mav.attitude_send(m.time_usec // 1000, r, p, y + math.radians(yaw_offset_deg), *w)
        rx.mav.vision_position_estimate_send(m.time_usec, *ned[i], r, p, y)
        rx.mav.vision_speed_estimate_send(m.time_usec, *grid.vel_n_mps[i])

    return on_msg


@pytest.mark.live
@pytest.mark.parametrize(("yaw_offset_deg", "origin_shift_m"), [(0.0, 0.0), (2.0, 120.0)])
def test_score_of_truth_answers(tmp_path: Path, yaw_offset_deg: float, origin_shift_m: float) -> None:
    port, score = free_port(), tmp_path / "score.json"
    rx = udp_rx(port)
    args = ("--duration", "5", "--speedup", "10", "--score-after", "1", "--score", str(score))
    with sitl(tmp_path, *args, "--link", f"udpout:127.0.0.1:{port}") as proc:
        collect(rx, proc, _fake_companion(rx, 5.0, yaw_offset_deg, origin_shift_m))
        assert proc.wait(10) == 0
    rx.close()
    r = json.loads(score.read_text())
    a = r["attitude"]
    assert a["roll_rms_deg"] < 1e-4 and a["pitch_rms_deg"] < 1e-4
    assert a["yaw_rms_deg"] == pytest.approx(yaw_offset_deg, abs=1e-4)
    assert a["yaw_abs_max_deg"] == pytest.approx(yaw_offset_deg, abs=1e-4)
    assert r["position_rms_m"] < 2e-3 and r["velocity_rms_mps"] < 1e-5
    assert r["origin"]["set_by_companion"] is bool(origin_shift_m)
    assert r["received"]["ATTITUDE"] >= 120 and r["received"]["VISION_POSITION_ESTIMATE"] >= 120
    assert r["rates_hz"]["ATTITUDE"] == pytest.approx(25.0, rel=0.1)  # every other IMU message of 50 Hz
    assert r["latency_ms"]["n"] >= 200 and 0.0 < r["latency_ms"]["median"] < 500.0
    assert (r["scenario"], r["seed"], r["duration_s"]) == ("paper", 0, 5.0)


# ---- (3) the pure parts --------------------------------------------------------------------------------------
def test_score_functions() -> None:
    assert sc.wrap_deg([179.0 + 3.0, -190.0, 180.0]).tolist() == pytest.approx([-178.0, 170.0, -180.0])
    err = sc.attitude_errors_deg([[0.0, 0.0, math.radians(-179.0)]], [[0.0, 0.0, math.radians(179.0)]])
    assert err[0, 2] == pytest.approx(2.0)
    t = np.array([0.0, 10.0, 20.0, 30.0])
    e = np.array([[9.0, 9.0, 9.0], [1.0, 2.0, -3.0], [1.0, 2.0, 3.0], [1.0, -2.0, 3.0]])
    s = sc.attitude_summary(t, e, 10.0)
    assert (s["roll_rms_deg"], s["pitch_rms_deg"], s["yaw_rms_deg"], s["yaw_abs_max_deg"], s["n"]) == (
        pytest.approx(1.0), pytest.approx(2.0), pytest.approx(3.0), 3.0, 3)  # fmt: skip
    assert sc.attitude_summary(t, e, 99.0)["yaw_rms_deg"] is None and sc.rms([]) is None
    assert sc.norm_rms(t, np.ones((4, 3)) * [3.0, 4.0, 0.0], np.zeros((4, 3)), 0.0) == pytest.approx(5.0)
    assert sc.rates_hz({"A": [0.5, 1.0, 1.5, 2.0, 3.0], "B": []}, 1.0, 3.0) == {"A": 2.0, "B": 0.0}
    assert sc.rates_hz({"A": [1.0]}, 5.0, 5.0) == {"A": None}
    lat = sc.latency_summary(list(np.arange(1.0, 101.0)))
    assert lat["median"] == 50.5 and lat["p99"] == pytest.approx(99.01) and lat["n"] == 100
    assert sc.latency_summary([])["median"] is None
    assert sc.boot_to_sim(12.0, 12.5, None) == 12.0
    assert sc.boot_to_sim(31.0, 61.0, 30.0) == 61.0  # after the reboot: boot + 30
    assert sc.boot_to_sim(0.5, 30.6, 30.0) == 30.5  # just after the reboot
    assert sc.boot_to_sim(29.9, 30.05, 30.0) == 29.9  # an estimate from just before it


def test_fault_parse_and_encoders() -> None:
    assert Fault.parse("garbage") == Fault("garbage", 30.0, 1.0)
    assert Fault.parse("crc:2.5") == Fault("crc", 2.5, 1.0) and Fault.parse("reorder:1:0.5") == Fault("reorder", 1, 0.5)
    for bad in ("nope", "crc:x", "crc:1:2:3", "crc:-1", "crc:nan"):
        with pytest.raises(ValueError):
            Fault.parse(bad)
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    m = mio.imu_message(mav, "raw", 5, [0.0, 1.0, -9.80665], [0.001, -0.0016, 100.0])
    assert (m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro) == (0, 102, -1000, 1, -2, 32767)  # rounded, clipped
    h = mio.imu_message(mav, "highres", 5, [0.0, 1.0, -9.8], [0.1, 0.2, 0.3])
    assert h.fields_updated == 0x3F and h.zacc == pytest.approx(-9.8) and h.time_usec == 5
    assert mio.imu_message(mav, "scaled", 12345, [0, 0, 0], [0, 0, 0]).time_boot_ms == 12
    north = GpsFix(0.0, 0.5, 2.0, 50.0, np.array([5.0, -1e-6, 0.0]), 3, 1.0, 2.0, 0.3, 12)
    g = mio.gps_raw_int(mav, 0, north)
    assert g.cog == 0 and g.vel == 500 and (g.eph, g.epv, g.h_acc, g.v_acc, g.vel_acc) == (100, 200, 1000, 2000, 300)
    assert mio.gps_raw_int(mav, 0, GpsFix(0.0, 0.5, 2.0, 50.0, np.array([5.0, -0.01, 0.0]))).cog == 35989
    assert mio.gps_raw_int(mav, 0, GpsFix(0.0, 0.5, 2.0, 50.0, np.zeros(3))).eph == 65535  # accuracy unknown
    buf = bytes(m.pack(mav))  # with its CRC flipped the parser must reject the frame
    p = mav2.MAVLink(None)
    p.robust_parsing = True
    assert p.parse_buffer(mio.flip_crc(buf))[0].get_type() == "BAD_DATA"


def test_sensor_streams_match_simulate() -> None:
    scn = make_scenario("turn", duration_s=12.0)
    sim = simulate(scn, 3, camera=False)
    _, _, imu, gps = sensor_streams(scn, 3)
    live = list(imu)
    assert len(live) == len(sim.imu) == 1200
    pairs = zip(live, sim.imu, strict=True)
    assert all(a.time_s == b.time_s and np.array_equal(a.dvel_b_mps, b.dvel_b_mps) for a, b in pairs)
    assert [f.lat_rad for _, f in gps] == [f.lat_rad for _, f in sim.gps]


class CaptureLink:
    """A stand-in link that records every write: MockAutopilot in-process, unpaced."""

    fd = None
    address = "capture"

    def __init__(self) -> None:
        self.mav = mav2.MAVLink(self, srcSystem=1, srcComponent=1)
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))

    def recv_msg(self) -> None:
        return None


def test_stream_is_deterministic_for_a_seed() -> None:
    def frames(seed: int) -> list[bytes]:
        link = CaptureLink()
        faults = [Fault("garbage", 1.0, 0.5), Fault("absurd_imu", 2.0)]
        scn = make_scenario("climb", duration_s=3.0)
        ap = MockAutopilot(link, scn, seed, speedup=0, faults=faults, out=io.StringIO())
        ap.drain_s = 0.0
        r = ap.run()
        assert r["estimates"] == 0 and r["sent"]["RAW_IMU"] == 150
        return link.frames

    a, b, c = frames(7), frames(7), frames(8)
    assert a == b and a != c


def _from_companion(build: Any) -> Any:
    """A message as it arrives from the companion (1:197), header and all."""
    tx, rx = mav2.MAVLink(None, srcSystem=1, srcComponent=197), mav2.MAVLink(None)
    return rx.parse_buffer(build(tx).pack(tx))[0]


def test_commands_and_odometry_in_process() -> None:
    link = CaptureLink()
    scn = make_scenario("paper", duration_s=10.0)
    ap = MockAutopilot(link, scn, 0, speedup=0, score_after_s=0.0, out=io.StringIO())

    def interval(msg_id: int, us: float) -> Any:
        cmd = mav2.MAV_CMD_SET_MESSAGE_INTERVAL
        return _from_companion(lambda tx: tx.command_long_encode(1, 1, cmd, 0, msg_id, us, 0, 0, 0, 0, 0))

    steps = [(24, 2e6, "gps_k", 2), (24, 1e5, "gps_k", 1), (27, 2500, "imu_k", 1), (27, -1, "imu_k", 0),
             (27, 0, "imu_k", 2), (27, 1e6 / 30, "imu_k", 3)]  # fmt: skip
    for msg_id, us, attr, k in steps:  # GPS every k-th fix (≤ 1 Hz); IMU every k-th of 100 Hz, −1 off, 0 default
        ap.handle(interval(msg_id, us))
        assert getattr(ap, attr) == k, (msg_id, us)
    ap.handle(interval(30, 5e5))
    assert ap.periods_s["ATTITUDE"] == 0.5
    ap.handle(interval(105, 1e4))  # HIGHRES_IMU: not what this autopilot streams
    p = mav2.MAVLink(None)
    acks = [m.result for f in link.frames for m in p.parse_buffer(f) or [] if m.get_type() == "COMMAND_ACK"]
    assert acks == [0] * 7 + [mav2.MAV_RESULT_UNSUPPORTED]
    st = ap.truth.state([2.0])
    C = st.C_b_n[0]
    q, v_b = dcm_to_quat(C).tolist(), (C.T @ st.vel_n_mps[0]).tolist()
    ap.now = 2.0
    frd, ned, nan21 = mav2.MAV_FRAME_BODY_FRD, mav2.MAV_FRAME_LOCAL_NED, [math.nan] * 21
    odo = (2_000_000, ned, frd, 0, 0, 0, q, *v_b, 0, 0, 0, nan21, nan21)
    ap.handle(_from_companion(lambda tx: tx.odometry_encode(*odo)))
    r = ap.score()
    assert r["velocity_source"] == "ODOMETRY" and r["velocity_rms_mps"] < 1e-5 and r["received"] == {
        "COMMAND_LONG": 8, "ODOMETRY": 1}  # fmt: skip


@pytest.mark.parametrize(("kind", "name"), [("scaled", "SCALED_IMU"), ("highres", "HIGHRES_IMU")])
def test_imu_message_kinds(kind: str, name: str) -> None:
    link = CaptureLink()
    ap = MockAutopilot(link, make_scenario("paper", duration_s=1.0), 0, speedup=0, imu_msg=kind, out=io.StringIO())
    ap.drain_s = 0.0
    ap.run()
    p = mav2.MAVLink(None)
    imu = [m for f in link.frames for m in p.parse_buffer(f) or [] if m.get_type() == name]
    assert len(imu) == 50
    if kind == "scaled":
        assert imu[0].time_boot_ms == 20 and abs(imu[0].zacc + 998) < 8
    else:
        assert imu[0].time_usec == 20000 and imu[0].fields_updated == 0b111111
        assert imu[0].zacc == pytest.approx(-9.79, abs=0.01)


# ---- (4) faults on the wire ----------------------------------------------------------------------------------
def _datagrams(sock: socket.socket, proc: subprocess.Popen[str]) -> list[bytes]:
    out: list[bytes] = []
    sock.settimeout(0.1)
    deadline = time.monotonic() + 25.0
    while time.monotonic() < deadline:
        try:
            out.append(sock.recv(65535))
        except TimeoutError:
            if proc.poll() is not None:
                break
    return out


def _parse(d: bytes) -> Any:
    p = mav2.MAVLink(None)
    p.robust_parsing = True
    msgs = p.parse_buffer(d) or []
    good = [m for m in msgs if m.get_type() != "BAD_DATA"]
    return good[0] if len(good) == 1 and len(d) == len(good[0].get_msgbuf()) else None


@pytest.mark.live
def test_faults_on_the_wire(tmp_path: Path) -> None:
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        sock.bind(("127.0.0.1", port))
        faults = ["garbage:0.5:0.5", "crc:1.0:0.5", "absurd_imu:1.6", "gps_nofix:2.5:1", "duplicate:3.9:0.2",
                  "reorder:4.3:0.2", "time_jump:5.0"]  # fmt: skip
        args = ["--duration", "6", "--speedup", "10", "--link", f"udpout:127.0.0.1:{port}"]
        args += ["--score", str(tmp_path / "s")]
        with sitl(tmp_path, *args, *[x for f in faults for x in ("--fault", f)]) as proc:
            grams = _datagrams(sock, proc)
            assert proc.wait(10) == 1
    injected = [f["injected"] for f in json.loads((tmp_path / "s").read_text())["faults"]]
    assert injected == [3, 3, 1, 1, 10 + 1, 10, 1]
    parsed = [(_parse(d), d) for d in grams]
    bad = [d for m, d in parsed if m is None]
    crc = [d for d in bad if d[0] == 0xFD and len(d) == 12 + d[1] and int.from_bytes(d[7:10], "little") == 27]
    assert len(crc) == 3 and len(bad) - len(crc) == 3  # 0.5 s windows, one every 0.2 s
    good = [(m, d) for m, d in parsed if m is not None]
    imu = [(m, d) for m, d in good if m.get_type() == "RAW_IMU"]
    t = [m.time_usec for m, _ in imu]
    absurd = [m for m, _ in imu if abs(m.xacc) == 32000]
    assert len(absurd) == 1 and absurd[0].time_usec == 1_600_000
    assert all(abs(v) == 32000 for v in (absurd[0].yacc, absurd[0].zacc, absurd[0].xgyro, absurd[0].zgyro))
    gps = [m for m, _ in good if m.get_type() == "GPS_RAW_INT"]
    fixes = [(g.time_usec, g.fix_type) for g in gps[1:5]]
    assert fixes == [(1_000_000, 3), (2_000_000, 3), (3_000_000, 0), (4_000_000, 3)]  # no fix inside 2.5–3.5 s
    assert gps[4].time_usec == gps[5].time_usec == 4_000_000  # duplicated within 3.9–4.1 s
    dup = [d for (_, d), (_, d2) in itertools.pairwise(imu) if d == d2]
    assert len(dup) == 10 and t.count(3_900_000) == 2 and t.count(4_080_000) == 2 and t.count(4_100_000) == 1
    i = t.index(4_320_000)
    assert t[i - 1 : i + 11] == [4_280_000, 4_320_000, 4_300_000, 4_360_000, 4_340_000, 4_400_000, 4_380_000,
                                 4_440_000, 4_420_000, 4_480_000, 4_460_000, 4_500_000]  # fmt: skip
    j = t.index(0)  # the reboot: 5.0 s of sim is boot time 0
    assert t[j - 1] == 4_980_000 and t[j + 1] == 20_000 and sum(b < a for a, b in itertools.pairwise(t)) == 1 + 5
    st = [m.time_boot_ms for m, _ in good if m.get_type() == "SYSTEM_TIME"]
    assert st[-3:] == [4000, 0, 1000]


# ---- (5) command line ----------------------------------------------------------------------------------------
def test_bad_arguments_exit_2_with_one_line() -> None:
    cases = [
        ["--speedup", "-1"],
        ["--fault", "nope"],
        ["--fault", "garbage:x"],
        ["--scenario", "moon"],
        ["--imu-msg", "fast"],
        ["--link", "bogus"],
        ["--link", "udpin:127.0.0.1:99999"],
        ["--link", "udpout:127.0.0.1"],
        ["--score", "/nonexistent/dir/s.json"],
    ]
    procs = [subprocess.Popen(sitl_cmd(*c), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cases]
    for c, p in zip(cases, procs, strict=True):
        out, err = p.communicate(timeout=30)
        assert p.returncode == 2, c
        assert out == "" and err.count("\n") == 1 and err.startswith("companion-sitl: error:"), (c, err)


@pytest.mark.live
def test_sigterm_ends_in_order(tmp_path: Path) -> None:
    score = tmp_path / "s.json"
    args = ("--duration", "600", "--link", f"udpout:127.0.0.1:{free_port()}", "--score", str(score))
    with sitl(tmp_path, *args) as proc:
        deadline = time.monotonic() + 20.0
        while "sim " not in (tmp_path / "sitl.out").read_text() and time.monotonic() < deadline:
            time.sleep(0.05)  # the first status line: streaming, handlers installed
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 1
    text = (tmp_path / "sitl.out").read_text()
    assert "Traceback" not in text and "no estimate arrived" in text
    assert 0.5 < json.loads(score.read_text())["duration_s"] < 10.0


@pytest.mark.live
def test_serial_link_on_a_pty(tmp_path: Path) -> None:
    pytest.importorskip("serial")
    master, slave = os.openpty()
    data = bytearray()
    try:
        args = ("--duration", "2", "--speedup", "20", "--baud", "115200", "--link", os.ttyname(slave))
        with sitl(tmp_path, *args) as proc:
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                if select.select([master], [], [], 0.1)[0]:
                    data += os.read(master, 65536)
                elif proc.poll() is not None:
                    break
            assert proc.wait(10) == 1
    finally:
        os.close(master)
        os.close(slave)
    p = mav2.MAVLink(None)
    p.robust_parsing = True
    names = [m.get_type() for m in p.parse_buffer(bytes(data)) or []]
    assert names.count("RAW_IMU") == 100 and names.count("HEARTBEAT") == 3 and "BAD_DATA" not in names


def test_describe(capsys: pytest.CaptureFixture[str]) -> None:
    from sitl.cli import main

    assert main(["--describe", "--duration", "5"]) == 0
    assert "GPS fixes 6" in capsys.readouterr().out
