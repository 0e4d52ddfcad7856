"""The ground-station link: forwarding both ways, the parameter protocol and its persistence, commands,
diagnostics, MAVLink 2 signing, and MAVProxy as the real ground station.

Separate processes on loopback: ``companion run`` between a fake autopilot or ``companion-sitl`` and a fake ground
station (pymavlink) or MAVProxy. Waits have generous guards; nothing asserts on wall-clock durations.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import os
import select
import signal
import socket
import subprocess
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from companion.adapters.mavlink_io import mavlink, mavutil
from companion.adapters.signing import LinkSigning, load_key, timestamp_now
from companion.onboard.config import ConfigError, config_from_dict
from companion.onboard.params import BY_NAME, INT32, PARAMS, REAL32, decode, encode, normalize

from . import mavproxy_venv
from .e2e_util import BIN, free_port, process, sitl_cmd

REPO = Path(__file__).resolve().parents[1]
KEY = bytes(range(1, 33))  # fixed test key
GCS = (255, 190)  # MAVProxy's ids
M = mavlink


# -- helpers ----------------------------------------------------------------------------------------------
class Peer:
    """One pymavlink endpoint of the test (a fake autopilot or a fake ground station) that keeps what it hears."""

    def __init__(self, url: str, sysid: int, compid: int) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
        self.conn.mav.robust_parsing = True
        self.heard: list = []  # everything
        self._unread: deque = deque()  # what :meth:`wait` has not looked at yet

    def pump(self, seconds: float = 0.05) -> list:
        new = []
        end = time.monotonic() + seconds
        while True:
            while (m := self.conn.recv_msg()) is not None:
                new.append(m)
            left = end - time.monotonic()
            if left <= 0:
                break
            select.select([self.conn.fd], [], [], min(left, 0.02))
        self.heard += new
        self._unread += new
        return new

    def wait(self, pred: Callable, what: str, timeout: float = 20.0, tick: Callable | None = None):
        """The next message for which ``pred`` holds (those before it are passed over); fails naming ``what``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            while self._unread:
                m = self._unread.popleft()
                if pred(m):
                    return m
            if tick is not None:
                tick()
            self.pump(0.05)
        raise AssertionError(f"never heard {what}")

    def ever(self, pred: Callable, what: str, timeout: float = 20.0):
        """Like :meth:`wait`, but a message heard at any time counts (for events whose order is not fixed)."""
        for m in self.heard:
            if pred(m):
                return m
        return self.wait(pred, what, timeout)

    def skip(self, seconds: float = 0.2) -> None:
        """Pass over everything heard so far (and for ``seconds`` more): later waits see only what follows."""
        self.pump(seconds)
        self._unread.clear()

    def send(self, msg) -> bytes:
        self.conn.mav.send(msg)
        return bytes(msg.get_msgbuf())

    def close(self) -> None:
        self.conn.close()


def _is(m, mtype: str, src: tuple[int, int] | None = None) -> bool:
    return m.get_type() == mtype and (src is None or (m.get_srcSystem(), m.get_srcComponent()) == src)


def _heartbeat() -> object:
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)


# [gcs] of a wired ground station (these tests measure our output rates there): no radio budget, full rates
WIRED = "max_bytes_per_s = 0\nattitude_hz = 1000.0\nestimate_hz = 1000.0\n"


def _config(tmp: Path, gcs_port: int, extra: str = "", gcs: str = "") -> Path:
    p = tmp / "companion.toml"
    p.write_text(
        f'state_directory = "{tmp / "state"}"\n[gcs]\nenabled = true\nurl = "udpout:127.0.0.1:{gcs_port}"\n{gcs}{extra}'
    )
    return p


def _companion(cfg: Path, link_port: int, health: Path) -> list[str]:
    return [str(BIN / "companion"), "run", "--config", str(cfg), "--link", f"udpin:127.0.0.1:{link_port}",
            "--no-zenoh", "--no-record", "--health-file", str(health)]  # fmt: skip


def _param(gcs: Peer, name: str, tick: Callable, value: float | None = None):
    """PARAM_SET (value given) or PARAM_REQUEST_READ by name to component 197; the PARAM_VALUE that answers."""
    if value is None:
        gcs.send(M.MAVLink_param_request_read_message(1, 197, name.encode(), -1))
    else:
        p = BY_NAME[name]
        gcs.send(M.MAVLink_param_set_message(1, 197, name.encode(), encode(p, value, False), p.type))
    return gcs.wait(lambda m: _is(m, "PARAM_VALUE", (1, 197)) and m.param_id == name, f"PARAM_VALUE {name}",
                    tick=tick)  # fmt: skip


def _command(gcs: Peer, cmd: int, tick: Callable, p1: float = 0.0):
    gcs.send(M.MAVLink_command_long_message(1, 197, cmd, 0, p1, 0, 0, 0, 0, 0, 0))
    return gcs.wait(lambda m: _is(m, "COMMAND_ACK", (1, 197)) and m.command == cmd, f"COMMAND_ACK {cmd}", tick=tick)


def _health(path: Path) -> dict:
    return json.loads(path.read_text())["service"]


# -- unit level ---------------------------------------------------------------------------------------------
def test_param_table_encoding_and_ranges() -> None:
    assert all(len(p.name) <= 16 for p in PARAMS) and len(PARAMS) <= 16
    for p in PARAMS:
        assert p.type in (REAL32, INT32) and p.spec.lo <= p.spec.hi
    vis = BY_NAME["CMP_VIS_EN"]
    # INT32 both ways: ArduPilot's C cast (the integer as a float), PX4's bytewise (the integer's bytes)
    assert encode(vis, 1, bytewise=False) == 1.0
    assert encode(vis, 1, bytewise=True) == pytest.approx(1.4e-45)  # the float whose bits are int32 1
    assert decode(vis, encode(vis, 1, True), True) == 1.0
    minin = BY_NAME["CMP_VIS_MININL"]
    for v in (2, 8, 500):
        assert decode(minin, encode(minin, v, True), True) == v
    att = BY_NAME["CMP_ATT_HZ"]
    assert normalize(att, float(np.float32(0.1 + 19.9))) == 20.0  # float32 from the wire, as the user typed it
    assert normalize(BY_NAME["CMP_GYR_NSD"], float(np.float32(0.002))) == 0.002
    assert normalize(att, 500.0) is None and normalize(att, math.nan) is None
    assert normalize(vis, 0.5) is None and normalize(vis, 2) is None


def _propagated_alike(a, b, seconds: float = 2.0) -> None:
    """Propagate filters ``a`` and ``b`` (same nominal state) with the same level IMU samples; their covariances
    must then agree: same process noise."""
    from companion.nav.types import ImuSample

    g = 9.80665
    for _ in range(int(seconds * 100)):
        smp = ImuSample(a.time_s + 0.01, 0.01, np.array([1e-5, -2e-5, 3e-5]), np.array([0.0, 0.0, -g * 0.01]))
        a.propagate(smp)
        b.propagate(ImuSample(smp.time_s, smp.dt_s, smp.dtheta_b_rad.copy(), smp.dvel_b_mps.copy()))
    a.flush()
    b.flush()
    # The live filter carries a clone and its strapdown's previous sample: equal to rounding, not bit for bit,
    # each element against the scale of its row and column (a small cross term carries the rounding of both).
    pa, pb = a.P[:15, :15], b.P[:15, :15]
    d = np.sqrt(np.diag(pb))
    np.testing.assert_array_less(np.abs(pa - pb), 1e-5 * np.outer(d, d) + 1e-15)


def test_config_refuses_loops_and_missing_keys() -> None:
    with pytest.raises(ConfigError, match="same UDP port"):
        config_from_dict({"gcs": {"enabled": True, "url": "udpout:127.0.0.1:14550"}})
    with pytest.raises(ConfigError, match="key_file"):
        config_from_dict({"signing": {"enabled": True}})
    with pytest.raises(ConfigError, match="allow_unsigned"):
        config_from_dict({"signing": {"allow_unsigned": ["NOT_A_MESSAGE"]}})
    with pytest.raises(ConfigError, match=r"gcs\.url"):
        config_from_dict({"gcs": {"url": "udp://127.0.0.1:14550"}})
    for bad in (["256"], ["255:300"], ["MAVProxy"], ["255:"]):
        with pytest.raises(ConfigError, match=r"gcs\.ground_station_ids"):
            config_from_dict({"gcs": {"ground_station_ids": bad}})
    from companion.onboard.gcs_config import parse_ids

    assert parse_ids(["255", "250:190", "7:*"]) == {(255, None), (250, 190), (7, None)}


def test_signing_raw_frames(tmp_path: Path) -> None:
    """A forwarded frame signed here keeps system, component and sequence, and pymavlink (as a ground station)
    accepts it with the key; tampered, replayed and unsigned frames are told apart."""
    (tmp_path / "raw").write_bytes(KEY)
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    (tmp_path / "bad").write_text("not a key")
    assert load_key(tmp_path / "raw") == KEY == load_key(tmp_path / "hex")
    with pytest.raises(ValueError, match="32 raw bytes or 64 hex"):
        load_key(tmp_path / "bad")
    enc = M.MAVLink(None, srcSystem=1, srcComponent=1)
    enc.seq = 77
    frame = _heartbeat().pack(enc)
    signer = LinkSigning(KEY, 1, frozenset({M.MAVLINK_MSG_ID_RADIO_STATUS}))
    signed = signer.sign(frame)
    rx = M.MAVLink(None)
    rx.signing.secret_key = KEY  # pymavlink verifies: no allow_unsigned_callback, so only good signatures pass
    (m,) = rx.parse_buffer(signed)
    assert m.get_type() == "HEARTBEAT" and m.get_signed() and (m.get_srcSystem(), m.get_seq()) == (1, 77)
    assert signer.sign(signed) == signed  # already signed: unchanged
    check = LinkSigning(KEY, 0)
    parser = M.MAVLink(None)
    assert check.check(parser.parse_buffer(signed)[0]) == "signed"
    assert check.check(parser.parse_buffer(signed)[0]) == "replayed"
    assert check.check(parser.parse_buffer(frame)[0]) == "unsigned"
    tampered = bytearray(signer.sign(frame))
    tampered[-1] ^= 1
    assert check.check(parser.parse_buffer(bytes(tampered))[0]) == "bad_signature"
    radio = M.MAVLink_radio_status_message(200, 190, 100, 80, 70, 0, 0).pack(enc)
    assert LinkSigning(KEY, 0, signer.allow_unsigned).check(parser.parse_buffer(radio)[0]) == "unsigned_allowed"


def test_live_parameters_reach_the_running_filter(tmp_path: Path) -> None:
    """In process, requests arriving over the autopilot link (a ground station behind the autopilot): live
    parameters change what the running navigator uses, and a PX4 autopilot switches INT32 to bytewise."""
    from companion.nav.config import apply_imu_profile
    from companion.onboard.config import ServiceConfig

    from .test_service import _Conn

    cfg = ServiceConfig()
    apply_imu_profile(cfg.filter, "paper-raw-imu")  # the paper flight's IMU, as the simulator flies it
    cfg.state_directory = str(tmp_path)
    conn = _Conn()
    svc, ap = _flying_service(cfg, conn)
    gcs = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])

    def ask(msg) -> list:
        conn.sink.buf.clear()
        ap.feed_bytes(msg.pack(gcs))
        return M.MAVLink(None).parse_buffer(bytes(conn.sink.buf)) or []

    def set_(name: str, value: float) -> None:
        p = BY_NAME[name]
        (v,) = [m for m in ask(M.MAVLink_param_set_message(1, 197, name.encode(), value, p.type))
                if m.get_type() == "PARAM_VALUE"]  # fmt: skip
        assert v.param_value == pytest.approx(value, rel=1e-7)  # float32 on the wire

    from companion.nav.filter import ErrorStateFilter

    set_("CMP_GYR_NSD", 0.004)  # above the default 0.003: the yaw variance must grow accordingly from now on
    assert svc.nav.cfg.imu.gyro_noise_rps_per_sqrt_hz == 0.004
    f = svc.nav.filter
    f.flush()  # both start a covariance interval here
    fresh = ErrorStateFilter(svc.nav.cfg, f.nav.copy(), P0=f.P[:15, :15].copy())  # built with the new noise
    p_yaw = f.P[8, 8]
    _propagated_alike(f, fresh)
    assert f.P[8, 8] - p_yaw > 0.9 * 0.004**2 * 2.0  # σ² of the new density over the 2 s
    set_("CMP_GPS_GATE", 0.99)
    assert svc.nav.cfg.gps.gate_prob == 0.99
    set_("CMP_VIS_EN", 0)
    assert svc.nav.cfg.vision.enabled is False and svc.nav.vision.cfg.enabled is False
    set_("CMP_VIS_MININL", 12)
    assert svc.nav.vision.cfg.min_inliers == 12
    # broadcast PARAM_REQUEST_LIST: answered (and would be forwarded); a PX4 autopilot: INT32 bytewise
    px4 = M.MAVLink(None, srcSystem=1, srcComponent=1)
    ap.feed_bytes(M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_PX4, 0, 0, 4, 3).pack(px4))
    values = {m.param_id: m for m in ask(M.MAVLink_param_request_list_message(1, 0)) if m.get_type() == "PARAM_VALUE"}
    assert len(values) == len(PARAMS)
    assert decode(BY_NAME["CMP_VIS_MININL"], values["CMP_VIS_MININL"].param_value, bytewise=True) == 12
    assert values["CMP_VIS_MININL"].param_value != 12.0  # not C-cast any more
    stored = json.loads((tmp_path / "params.json").read_text())
    assert stored["format"] == "companion-params/1" and stored["params"]["CMP_VIS_MININL"] == 12


def _flying_service(cfg, conn=None):
    """A service with its ground station over ``conn`` (an in-memory link by default), 8 s into the paper flight
    fed through the test's autopilot encoder: filter initialized."""
    from companion.onboard.gcs import GroundStation
    from companion.onboard.params import ParamStore
    from companion.onboard.service import CompanionService
    from sitl.scenarios import make_scenario, simulate

    from .test_service import _Autopilot, _Conn

    svc = CompanionService(cfg, conn or _Conn())
    key = load_key(cfg.signing.key_file) if cfg.signing.enabled else None
    svc.ground = GroundStation(cfg, ParamStore(cfg), key)
    svc.ground.bind(svc)
    ap = _Autopilot(svc)
    ap.feed_bytes(ap.frame(_heartbeat()))
    for _t, kind, x in simulate(make_scenario("paper", duration_s=8.0), 0, camera=False).events():
        ap.feed(kind, x)
    assert svc.nav.filter is not None
    return svc, ap


def test_signing_protects_parameters_and_commands_on_the_autopilot_link(tmp_path: Path) -> None:
    """Signing on for the ground station and off for the autopilot link (as shipped): an unsigned or wrongly signed
    PARAM_SET or filter reset arriving over the autopilot link (any local process can send to it) is refused and
    counted; signed with our key (a ground station behind the autopilot's radio) it is carried out. Reads stay
    open."""
    from companion.onboard.config import ServiceConfig

    (tmp_path / "key").write_text(KEY.hex())
    os.chmod(tmp_path / "key", 0o600)
    cfg = ServiceConfig()
    cfg.state_directory = str(tmp_path)
    cfg.signing.enabled, cfg.signing.key_file = True, str(tmp_path / "key")
    svc, ap = _flying_service(cfg)
    plain = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    wrong = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    wrong.signing.secret_key, wrong.signing.sign_outgoing = bytes(32 * [0x55]), True
    signed = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    signed.signing.secret_key, signed.signing.sign_outgoing, signed.signing.link_id = KEY, True, 2
    wrong.signing.timestamp = signed.signing.timestamp = timestamp_now()

    def replies(enc, msg) -> list:
        svc.conn.sink.buf.clear()
        ap.feed_bytes(msg.pack(enc))
        return M.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or []

    def set_att(enc, hz: float) -> float:
        (v,) = [m for m in replies(enc, M.MAVLink_param_set_message(1, 197, b"CMP_ATT_HZ", hz, REAL32))
                if m.get_type() == "PARAM_VALUE"]  # fmt: skip
        return v.param_value

    def reset(enc) -> int:
        (ack,) = [m for m in replies(enc, M.MAVLink_command_long_message(1, 197, M.MAV_CMD_USER_1, 0, 1, 0, 0, 0, 0,
                  0, 0)) if m.get_type() == "COMMAND_ACK"]  # fmt: skip
        return ack.result

    resets = svc.nav.reset_counter
    assert set_att(plain, 20.0) == 50.0 and set_att(wrong, 21.0) == 50.0  # answered with the value unchanged
    assert reset(plain) == M.MAV_RESULT_DENIED and reset(wrong) == M.MAV_RESULT_DENIED
    assert cfg.outputs.attitude_hz == 50.0 and svc.nav.reset_counter == resets and svc.nav.filter is not None
    assert not (tmp_path / "params.json").exists()
    c = svc.counters
    assert c["params.refused_unsigned"] == 2 and c["command.refused_unsigned"] == 2 and c["command.reset"] == 0
    assert any(m.get_type() == "PARAM_VALUE" for m in replies(plain, M.MAVLink_param_request_list_message(1, 197)))
    # signed with our key: carried out
    assert set_att(signed, 20.0) == 20.0 and cfg.outputs.attitude_hz == 20.0
    assert reset(signed) == M.MAV_RESULT_ACCEPTED and svc.nav.reset_counter == resets + 1
    assert c["params.set"] == 1 and c["command.reset"] == 1


def test_without_signing_only_ground_stations_via_the_autopilot_address_may_write(tmp_path: Path) -> None:
    """No signing, a udpin autopilot link: a PARAM_SET or reset from a ground-station identity carried over the
    autopilot's own address is carried out; the same from another local port, or from an identity not in
    gcs.ground_station_ids over the autopilot's address, is refused and counted."""
    from companion.adapters.mavlink_io import open_link
    from companion.onboard.config import ServiceConfig

    cfg = ServiceConfig()
    cfg.state_directory = str(tmp_path)
    cfg.link.url = f"udpin:127.0.0.1:{free_port()}"
    conn = open_link(cfg.link.url, 1, 197, rcvbuf_bytes=0)
    dest = conn.port.getsockname()
    ap_sock, other = socket.socket(type=socket.SOCK_DGRAM), socket.socket(type=socket.SOCK_DGRAM)
    try:
        ap_sock.bind(("127.0.0.1", 0))
        other.bind(("127.0.0.1", 0))
        ap_sock.sendto(_heartbeat().pack(M.MAVLink(None, srcSystem=1, srcComponent=1)), dest)
        svc, _ = _flying_service(cfg, conn)  # the flight in memory; the link has heard the autopilot's HEARTBEAT
        for _ in range(5):
            svc.link.read_available()
        gcs = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
        stranger = M.MAVLink(None, srcSystem=42, srcComponent=1)

        def via(sock, enc, msg) -> None:
            sock.sendto(msg.pack(enc), dest)
            for _ in range(3):
                svc.link.read_available()

        def set_att(hz: float):
            return M.MAVLink_param_set_message(1, 197, b"CMP_ATT_HZ", hz, REAL32)

        reset = M.MAVLink_command_long_message(1, 197, M.MAV_CMD_USER_1, 0, 1, 0, 0, 0, 0, 0, 0)
        resets = svc.nav.reset_counter
        via(other, gcs, set_att(20.0))  # the ground station's identity, from another port
        via(other, gcs, reset)
        via(ap_sock, stranger, set_att(21.0))  # the autopilot's address, not a ground station's identity
        assert cfg.outputs.attitude_hz == 50.0 and svc.nav.reset_counter == resets
        assert svc.counters["params.refused_source"] == 2 and svc.counters["command.refused_source"] == 1
        via(ap_sock, gcs, set_att(20.0))  # a ground station behind the autopilot
        via(ap_sock, gcs, reset)
        assert cfg.outputs.attitude_hz == 20.0 and svc.nav.reset_counter == resets + 1
    finally:
        conn.close()
        ap_sock.close()
        other.close()


def test_endpoint_drops_instead_of_queueing(tmp_path: Path) -> None:
    """A TCP ground station that stops reading gets at most max_queue_bytes waiting; the rest is dropped whole
    and counted, and what it does read is whole frames."""
    from collections import Counter

    from companion.adapters.gcs_endpoint import Endpoint

    port = free_port(socket.SOCK_STREAM)
    counters: Counter = Counter()
    ep = Endpoint(f"tcpin:127.0.0.1:{port}", lambda m, s: None, counters, max_queue_bytes=4096)
    ep.open()
    enc = M.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [M.MAVLink_raw_imu_message(i, i, 2, 3, 4, 5, 6, 7, 8, 9).pack(enc) for i in range(20000)]

    async def main() -> bytes:
        loop = asyncio.get_running_loop()
        ep.attach(loop)
        client = socket.socket()
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        client.connect(("127.0.0.1", port))
        while not ep.peers:
            await asyncio.sleep(0.01)
        ep._streams[0].sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)  # no megabytes in the kernel
        for f in frames:
            ep.send(f)
        waiting = max(len(s.out) for s in ep._streams)
        assert waiting <= 4096
        client.setblocking(False)
        got = bytearray()
        quiet = 0
        while quiet < 20:  # now read everything that was taken, until nothing more comes
            await asyncio.sleep(0.01)
            n = len(got)
            with contextlib.suppress(BlockingIOError):
                while chunk := client.recv(65536):
                    got += chunk
            quiet = quiet + 1 if len(got) == n and not any(s.out for s in ep._streams) else 0
        client.close()
        ep.close()
        return bytes(got)

    got = asyncio.run(main())
    assert counters["gcs.tx_dropped"] > 0
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(got) or []
    assert msgs and all(m.get_type() == "RAW_IMU" for m in msgs)  # no torn frame
    assert len(msgs) + counters["gcs.tx_dropped"] == len(frames)


def test_endpoint_udpin_answers_whoever_calls() -> None:
    """udpin: frames go to every ground station heard within peer_timeout_s, each with its own parser."""
    from collections import Counter

    from companion.adapters.gcs_endpoint import Endpoint

    port = free_port()
    counters: Counter = Counter()
    heard: list = []
    ep = Endpoint(f"udpin:127.0.0.1:{port}", lambda m, src: heard.append((m.get_type(), src)), counters)
    ep.open()
    enc = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    hb = _heartbeat().pack(enc)

    async def main() -> list[bytes]:
        ep.attach(asyncio.get_running_loop())
        ep.send(hb)  # nobody yet
        a, b = socket.socket(type=socket.SOCK_DGRAM), socket.socket(type=socket.SOCK_DGRAM)
        for s_ in (a, b):
            s_.setblocking(False)
            s_.sendto(hb, ("127.0.0.1", port))
        while len(heard) < 2:
            await asyncio.sleep(0.01)
        ep.send(hb)
        await asyncio.sleep(0.05)
        got = [a.recv(300), b.recv(300)]
        a.close()
        b.close()
        ep.close()
        return got

    assert asyncio.run(main()) == [hb, hb]
    assert counters["gcs.tx_no_peer"] == 1 and counters["gcs.tx"] == 1
    assert {t for t, _ in heard} == {"HEARTBEAT"} and len({src for _, src in heard}) == 2


def _udp(n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        s = socket.socket(type=socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        out.append(s)
    return out


def _waiting(socks: list[socket.socket]) -> int:
    """How many of ``socks`` have a datagram waiting."""
    n = 0
    for s in socks:
        with contextlib.suppress(BlockingIOError):
            s.recv(65535, socket.MSG_PEEK)
            n += 1
    return n


def test_endpoint_udpin_with_signing_answers_only_signed_ground_stations(tmp_path: Path) -> None:
    """With signing on, a udpin ground-station endpoint makes an address a peer only after a good signature from
    it: one-byte datagrams and unsigned frames from fresh ports get nothing, and do not push the signed ground
    station out of the 16-entry peer table."""
    from companion.onboard.config import ServiceConfig
    from companion.onboard.gcs import make_ground_station
    from companion.onboard.service import CompanionService

    from .test_service import _Conn

    (tmp_path / "key").write_text(KEY.hex())
    os.chmod(tmp_path / "key", 0o600)
    port = free_port()
    cfg = ServiceConfig()
    cfg.state_directory = str(tmp_path)
    cfg.gcs.enabled, cfg.gcs.url, cfg.gcs.relay_to_autopilot = True, f"udpin:127.0.0.1:{port}", False
    cfg.signing.enabled, cfg.signing.key_file = True, str(tmp_path / "key")
    svc = CompanionService(cfg, _Conn())
    ground = make_ground_station(cfg)
    svc.ground = ground
    ground.bind(svc)
    signer = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    signer.signing.secret_key, signer.signing.sign_outgoing, signer.signing.link_id = KEY, True, 1
    signer.signing.timestamp = ground.gcs_signing.state.timestamp
    plain = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    gcs_hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)

    async def main() -> tuple[list[bytes], int, int]:
        ground.start(asyncio.get_running_loop())
        (gcs,) = _udp(1)
        gcs.sendto(gcs_hb.pack(signer), ("127.0.0.1", port))
        noise, unsigned = _udp(200), _udp(40)
        for s_ in noise:
            s_.sendto(b"\x00", ("127.0.0.1", port))
        for s_ in unsigned:
            s_.sendto(gcs_hb.pack(plain), ("127.0.0.1", port))
        while svc.counters["gcs.rx_bytes"] < 200 + len(gcs_hb.pack(plain)) * 41:
            await asyncio.sleep(0.01)
        svc.say("to the ground station")
        await asyncio.sleep(0.05)
        got = []
        with contextlib.suppress(BlockingIOError):
            while True:
                got.append(gcs.recv(300))
        strangers = _waiting(noise + unsigned)
        peers = ground.endpoint.peers
        for s_ in (gcs, *noise, *unsigned):
            s_.close()
        ground.close()
        return got, strangers, peers

    got, strangers, peers = asyncio.run(main())
    texts = [m.text for m in M.MAVLink(None).parse_buffer(b"".join(got)) or [] if _is(m, "STATUSTEXT")]
    assert texts == ["companion: to the ground station"]  # the signed ground station still gets our frames
    assert strangers == 0 and peers == 1
    c = svc.counters
    assert c["gcs.rx_signed"] == 1 and c["gcs.rx_rejected_unsigned"] == 40 and c["gcs.rx_bad_data"] >= 1


def test_endpoint_udpin_full_table_keeps_the_ground_stations_it_has() -> None:
    """Without signing every MAVLink frame makes a peer, but a full table only takes a newcomer in place of a
    peer silent for peer_timeout_s: 40 fresh senders do not push out the 16 ground stations being heard."""
    from collections import Counter

    from companion.adapters.gcs_endpoint import MAX_UDP_PEERS, Endpoint

    port = free_port()
    counters: Counter = Counter()
    ep = Endpoint(f"udpin:127.0.0.1:{port}", lambda m, src: None, counters)
    ep.open()
    hb = _heartbeat().pack(M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1]))

    async def main() -> tuple[int, int]:
        ep.attach(asyncio.get_running_loop())
        first, late = _udp(MAX_UDP_PEERS), _udp(40)
        for s_ in first + late:
            s_.sendto(hb, ("127.0.0.1", port))
            while counters["gcs.rx_bytes"] < len(hb) * (1 + (first + late).index(s_)):
                await asyncio.sleep(0.005)
        ep.send(hb)
        await asyncio.sleep(0.05)
        n_first, n_late = _waiting(first), _waiting(late)
        for s_ in first + late:
            s_.close()
        ep.close()
        return n_first, n_late

    assert asyncio.run(main()) == (MAX_UDP_PEERS, 0)
    assert counters["gcs.peer_refused"] == 40


def test_a_ground_station_port_in_use_is_one_line_and_exit_2(tmp_path: Path) -> None:
    with socket.socket(type=socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        r = subprocess.run([str(BIN / "companion"), "run", "--gcs", f"udpin:127.0.0.1:{port}", "--link",
                            f"udpin:127.0.0.1:{free_port()}", "--no-zenoh", "--no-record"], capture_output=True,
                           text=True, timeout=60, cwd=tmp_path)  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"companion: error: cannot open ground-station link "
                                             f"'udpin:127.0.0.1:{port}': Address already in use"]  # fmt: skip


# -- processes ----------------------------------------------------------------------------------------------
@pytest.mark.live
def test_forwarding_parameters_commands_and_restart(tmp_path: Path) -> None:
    link, gport = free_port(), free_port()
    cfg, health = _config(tmp_path, gport), tmp_path / "health.json"
    ap = Peer(f"udpout:127.0.0.1:{link}", 1, 1)
    gcs = Peer(f"udpin:127.0.0.1:{gport}", *GCS)
    beat = [0.0]

    def tick() -> None:  # the fake autopilot's heartbeat, 5 Hz
        if time.monotonic() >= beat[0]:
            beat[0] = time.monotonic() + 0.2
            ap.send(_heartbeat())

    try:
        with process(_companion(cfg, link, health), tmp_path / "companion1.log"):
            gcs.wait(lambda m: _is(m, "HEARTBEAT", (1, 1)), "the autopilot's heartbeat via the companion", tick=tick)
            # autopilot → ground station, byte for byte: a signed frame (key unknown to us) and a plain one
            signer = M.MAVLink(None, srcSystem=1, srcComponent=1)
            signer.signing.secret_key, signer.signing.sign_outgoing = bytes(range(100, 132)), True
            signer.signing.link_id, signer.signing.timestamp = 3, 1000
            signer.seq = 200
            raw_signed = M.MAVLink_system_time_message(1_700_000_000_000_000, 1234).pack(signer)
            ap.conn.write(raw_signed)
            raw_plain = ap.send(M.MAVLink_system_time_message(1_700_000_000_000_001, 1235))
            for raw in (raw_signed, raw_plain):
                gcs.wait(lambda m, r=raw: bytes(m.get_msgbuf()) == r, "an autopilot frame unchanged", tick=tick)
            # ground station → autopilot, byte for byte; a request for us alone is not forwarded
            raw_cmd = gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 2, 0, 0, 0, 0, 0, 0))
            ap.wait(lambda m: bytes(m.get_msgbuf()) == raw_cmd, "the ground station's command unchanged", tick=tick)
            gcs.send(M.MAVLink_param_request_list_message(1, 197))
            values = {}
            while len(values) < len(PARAMS):
                m = gcs.wait(lambda m: _is(m, "PARAM_VALUE", (1, 197)), "16 PARAM_VALUE", tick=tick)
                values[m.param_index] = m
            assert [values[i].param_id for i in range(len(PARAMS))] == [p.name for p in PARAMS]
            assert all(v.param_count == len(PARAMS) for v in values.values())
            assert values[PARAMS.index(BY_NAME["CMP_VIS_EN"])].param_type == INT32
            assert values[PARAMS.index(BY_NAME["CMP_ATT_HZ"])].param_value == 50.0
            # read by index, set (live, INT32 C-cast since the autopilot is ArduPilot, out of range, restart)
            gcs.send(M.MAVLink_param_request_read_message(1, 197, b"", PARAMS.index(BY_NAME["CMP_VPE_HZ"])))
            m = gcs.wait(lambda m: _is(m, "PARAM_VALUE", (1, 197)), "PARAM_VALUE by index", tick=tick)
            assert (m.param_id, m.param_value) == ("CMP_VPE_HZ", 30.0)
            assert _param(gcs, "CMP_ATT_HZ", tick, 20.0).param_value == 20.0
            assert _param(gcs, "CMP_ATT_HZ", tick, 500.0).param_value == 20.0  # refused: out of range
            m = _param(gcs, "CMP_VIS_EN", tick, 0)
            assert (m.param_value, m.param_type) == (0.0, INT32)
            assert _param(gcs, "CMP_IMU_HZ", tick, 200.0).param_value == 200.0
            texts = [m.text for m in gcs.heard if _is(m, "STATUSTEXT", (1, 197))]
            texts += [m.text for m in gcs.pump(0.3) if _is(m, "STATUSTEXT", (1, 197))]
            assert any("CMP_ATT_HZ 500 refused" in t for t in texts), texts
            assert any("CMP_IMU_HZ = 200 after a restart" in t for t in texts), texts
            ap.pump(0.3)
            assert not any(_is(m, "PARAM_REQUEST_LIST") for m in ap.heard)  # ours alone: not forwarded
            assert any(_is(m, "PARAM_VALUE", (1, 197)) for m in ap.heard)  # our messages reach the autopilot too
            # commands
            ack = _command(gcs, M.MAV_CMD_USER_1, tick, p1=1)
            assert ack.result == M.MAV_RESULT_ACCEPTED and (ack.target_system, ack.target_component) == GCS
            reset = [m for m in gcs.heard if _is(m, "STATUSTEXT", (1, 197)) and "reset: commanded by 255:190" in m.text]
            assert reset and reset[0].severity == M.MAV_SEVERITY_NOTICE  # sent before the ACK
            assert _command(gcs, M.MAV_CMD_USER_1, tick, p1=7).result == M.MAV_RESULT_DENIED
            assert _command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, tick, p1=1).result == M.MAV_RESULT_UNSUPPORTED
            assert _command(gcs, M.MAV_CMD_REQUEST_MESSAGE, tick, p1=148).result == M.MAV_RESULT_ACCEPTED
            v = gcs.wait(lambda m: _is(m, "AUTOPILOT_VERSION", (1, 197)), "AUTOPILOT_VERSION", tick=tick)
            assert v.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            assert v.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            # the ground station goes away and comes back on the same port: frames flow again
            gcs.close()
            t_gone = time.monotonic()
            while time.monotonic() - t_gone < 1.0:
                tick()
                ap.pump(0.05)
            gcs = Peer(f"udpin:127.0.0.1:{gport}", *GCS)
            raw_back = ap.send(M.MAVLink_system_time_message(1_700_000_000_000_002, 1236))
            gcs.wait(lambda m: bytes(m.get_msgbuf()) == raw_back or _is(m, "HEARTBEAT", (1, 1)), "frames again",
                     tick=tick)  # fmt: skip
        stored = json.loads((tmp_path / "state" / "params.json").read_text())["params"]
        assert stored == {"CMP_ATT_HZ": 20.0, "CMP_VIS_EN": 0, "CMP_IMU_HZ": 200.0}
        c = _health(health)
        assert c["params.set"] == 3 and c["params.rejected"] == 1 and c["command.reset"] == 1
        assert c["command.unsupported"] == 1 and c["gcs.relayed"] >= 1 and c["gcs.tx_refused"] > 0
        assert "Traceback" not in (tmp_path / "companion1.log").read_text()
        # a restart: the persisted values override the TOML
        gcs.skip()  # nothing of the first process
        with process(_companion(cfg, link, health), tmp_path / "companion2.log"):
            gcs.wait(lambda m: _is(m, "HEARTBEAT", (1, 1)), "the restarted companion", tick=tick)
            assert _param(gcs, "CMP_ATT_HZ", tick).param_value == 20.0
            assert _param(gcs, "CMP_VIS_EN", tick).param_value == 0.0
            assert _param(gcs, "CMP_IMU_HZ", tick).param_value == 200.0
        log2 = (tmp_path / "companion2.log").read_text()
        assert "persisted parameters from" in log2 and '"rate_hz": 200.0' in log2  # the resolved config logged
    finally:
        ap.close()
        gcs.close()


@pytest.mark.live
def test_diagnostics_and_live_rate_with_the_simulator(tmp_path: Path) -> None:
    """companion-sitl (ideal camera tracks over Zenoh) → companion → fake ground station: our HEARTBEAT,
    STATUSTEXT state changes with their severities, NAMED_VALUE_FLOAT diagnostics; CMP_ATT_HZ takes effect."""
    link, gport, zport, sport = free_port(), free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    cfg = _config(tmp_path, gport, "[diagnostics]\nnamed_value_hz = 2.0\n", gcs=WIRED)
    health = tmp_path / "health.json"
    comp = [str(BIN / "companion"), "run", "--config", str(cfg), "--link", f"udpin:127.0.0.1:{link}",
            "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--no-record", "--health-file", str(health)]  # fmt: skip
    sim = sitl_cmd("--scenario", "paper", "--link", f"udpout:127.0.0.1:{link}", "--speedup", "4", "--duration", "60",
                   "--camera", "tracks", "--zenoh-connect", f"tcp/127.0.0.1:{zport}", "--zenoh-listen",
                   f"tcp/127.0.0.1:{sport}", "--seed", "3")  # fmt: skip
    gcs = Peer(f"udpin:127.0.0.1:{gport}", *GCS)
    try:
        with process(comp, tmp_path / "companion.log"), process(sim, tmp_path / "sitl.log"):
            hb = gcs.wait(lambda m: _is(m, "HEARTBEAT", (1, 197)), "the companion's HEARTBEAT", timeout=40)
            assert (hb.type, hb.autopilot) == (M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID)
            gcs.ever(lambda m: _is(m, "STATUSTEXT", (1, 197)) and "vision fusing" in m.text, "vision fusing",
                     timeout=40)  # fmt: skip
            names: dict[str, list] = {}
            while not {"CMP_HDGSD", "CMP_GPSNIS", "CMP_VISINL", "CMP_VISNIS"} <= names.keys():
                m = gcs.wait(lambda m: _is(m, "NAMED_VALUE_FLOAT", (1, 197)), "the four NAMED_VALUE_FLOAT")
                names.setdefault(m.name, []).append(m)
            _param(gcs, "CMP_ATT_HZ", lambda: None, 10.0)
            # ATTITUDE on sensor time: its time_boot_ms steps become 100 ms once the change has reached _emit
            att = []
            while len(att) < 40:
                m = gcs.wait(lambda m: _is(m, "ATTITUDE", (1, 197)), "ATTITUDE")
                att.append(m.time_boot_ms)
            steps = np.diff(att[-30:])
            assert np.median(steps) == pytest.approx(100, abs=2), steps
            gcs.pump(0.6)
        by_text = {m.text: m.severity for m in gcs.heard if _is(m, "STATUSTEXT", (1, 197))}
        init = [s for t, s in by_text.items() if "initialized from GPS" in t]
        assert init and init[0] == M.MAV_SEVERITY_NOTICE, by_text
        assert by_text["companion: vision fusing"] == M.MAV_SEVERITY_NOTICE
        assert by_text["companion: CMP_ATT_HZ = 10"] == M.MAV_SEVERITY_NOTICE
        sd = [m.value for m in names["CMP_HDGSD"]]
        assert all(0 < v < 30 for v in sd), sd  # heading σ in degrees
        assert all(v.value >= 8 for v in names["CMP_VISINL"])  # min_inliers
        assert all(m.value >= 0 for m in names["CMP_VISNIS"] + names["CMP_GPSNIS"])
        assert all(len(n) <= 10 for n in names)
        t = [m.time_boot_ms for m in names["CMP_HDGSD"]]
        assert t == sorted(t)  # stamped with sensor time
        assert "Traceback" not in (tmp_path / "companion.log").read_text()
    finally:
        gcs.close()


@pytest.mark.live
@pytest.mark.parametrize("autopilot", [False, True], ids=["gcs_link", "gcs_and_autopilot_links"])
def test_signing(tmp_path: Path, autopilot: bool) -> None:
    """Signing on the ground-station link (and, optionally, the autopilot link): unsigned and wrongly signed
    PARAM_SETs are refused and counted, a replayed one too, the allowed unsigned RADIO_STATUS passes, a signed
    PARAM_SET works; everything the ground station gets is signed, with system, component and sequence kept."""
    link, gport = free_port(), free_port()
    (tmp_path / "key").write_text(KEY.hex())
    os.chmod(tmp_path / "key", 0o600)
    extra = (f'[signing]\nenabled = true\nkey_file = "{tmp_path / "key"}"\nallow_unsigned = ["RADIO_STATUS"]\n'
             f"autopilot = {'true' if autopilot else 'false'}\n")  # fmt: skip
    cfg, health = _config(tmp_path, gport, extra), tmp_path / "health.json"
    ap = Peer(f"udpout:127.0.0.1:{link}", 1, 1)
    if autopilot:  # an autopilot with the same key, accepting only signed frames
        ap.conn.setup_signing(KEY, sign_outgoing=True, allow_unsigned_callback=None, link_id=0)
    gcs = Peer(f"udpin:127.0.0.1:{gport}", *GCS)
    gcs.conn.setup_signing(KEY, sign_outgoing=True, allow_unsigned_callback=None, link_id=1)  # only signed in
    beat, ap_sent = [0.0], {}

    def tick() -> None:
        if time.monotonic() >= beat[0]:
            beat[0] = time.monotonic() + 0.2
            raw = ap.send(_heartbeat())
            ap_sent[raw[4]] = raw  # by sequence number

    plain = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    wrong = M.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    wrong.signing.secret_key, wrong.signing.sign_outgoing = bytes(32 * [0x55]), True
    wrong.signing.link_id, wrong.signing.timestamp = 1, gcs.conn.mav.signing.timestamp

    def set_att(enc, value: float) -> bytes:
        return M.MAVLink_param_set_message(1, 197, b"CMP_ATT_HZ", value, REAL32).pack(enc)

    try:
        with process(_companion(cfg, link, health), tmp_path / "companion.log"):
            m = gcs.wait(lambda m: _is(m, "HEARTBEAT", (1, 1)), "a signed autopilot HEARTBEAT", tick=tick)
            got, sent = bytes(m.get_msgbuf()), ap_sent[m.get_seq()]
            assert m.get_signed() and got[3:-15] == sent[3 : len(got) - 15]  # sequence, ids, payload kept
            # autopilot frames unsigned: we signed them for the ground station (link 1); signed: passed unchanged
            assert m.get_link_id() == (0 if autopilot else 1)
            assert (got == sent) == autopilot
            gcs.conn.write(set_att(plain, 25.0))  # unsigned: refused
            gcs.conn.write(set_att(wrong, 26.0))  # wrong key: refused
            gcs.conn.write(M.MAVLink_radio_status_message(200, 190, 100, 80, 70, 0, 0).pack(plain))  # allowed
            radio = ap.wait(lambda m: _is(m, "RADIO_STATUS", GCS), "the allowed unsigned RADIO_STATUS", tick=tick)
            assert radio.get_signed() == autopilot  # signed for a signing autopilot link
            assert _param(gcs, "CMP_ATT_HZ", tick).param_value == 50.0  # neither took effect
            m = _param(gcs, "CMP_ATT_HZ", tick, 30.0)  # signed: works, and the answer is signed
            assert m.param_value == 30.0 and m.get_signed()
            replay = set_att(gcs.conn.mav, 31.0)  # signed with the right key
            gcs.conn.write(replay)
            gcs.wait(lambda m: _is(m, "PARAM_VALUE", (1, 197)) and m.param_value == 31.0, "the signed set", tick=tick)
            gcs.conn.write(replay)  # the same signed frame again: a replay
            if autopilot:
                # a ground station behind the autopilot asks over the (signed) autopilot link; unsigned is refused
                ap.send(M.MAVLink_param_request_read_message(1, 197, b"CMP_ATT_HZ", -1))
                m = ap.wait(lambda m: _is(m, "PARAM_VALUE", (1, 197)) and m.param_value == 31.0, "PARAM_VALUE",
                            tick=tick)  # fmt: skip
                assert m.get_signed()
                ap.conn.write(M.MAVLink_param_set_message(1, 197, b"CMP_ATT_HZ", 40.0, REAL32).pack(plain))
            for _ in range(10):
                tick()
                gcs.pump(0.05)
            assert _param(gcs, "CMP_ATT_HZ", tick).param_value == 31.0
        c = _health(health)
        assert c["gcs.rx_rejected_unsigned"] >= 1 and c["gcs.rx_rejected_bad_signature"] >= 1
        assert c["gcs.rx_rejected_replayed"] >= 1 and c["gcs.rx_unsigned_allowed"] >= 1
        assert c["params.set"] == 2  # 30 and 31 only
        if autopilot:
            assert c["mavlink.bad_data"] >= 1  # the unsigned PARAM_SET on the autopilot link
    finally:
        ap.close()
        gcs.close()


# -- MAVProxy, the real ground station -------------------------------------------------------------------------
@pytest.fixture(scope="session")
def mavproxy() -> Path:
    """MAVProxy's executable (tests/mavproxy_venv.py), or the test is skipped saying why it cannot be installed."""
    exe, why = mavproxy_venv.ensure()
    if exe is None:
        pytest.skip(why)
    return exe


@contextlib.contextmanager
def _mavproxy(exe: Path, args: list[str], log: Path, home: Path) -> Iterator[subprocess.Popen]:
    """MAVProxy headless (no console, no map), commands on its stdin; stopped whatever happens."""
    home.mkdir(exist_ok=True)
    env = dict(os.environ, HOME=str(home))  # its ~/.mavproxy stays in the test's directory
    env.pop("MAVLINK20", None)
    f = log.open("w")
    p = subprocess.Popen([str(exe), *args], stdin=subprocess.PIPE, stdout=f, stderr=subprocess.STDOUT, cwd=home,
                         env=env, text=True, start_new_session=True)  # fmt: skip
    try:
        yield p
    finally:
        if p.poll() is None:
            with contextlib.suppress(OSError):
                p.stdin.close()  # EOF on its input: it quits
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        f.close()


def _wait_output(log: Path, text: str, what: str, timeout: float = 60.0, since: int = 0) -> int:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pos = log.read_text().find(text, since)
        if pos >= 0:
            return pos + len(text)
        time.sleep(0.1)
    raise AssertionError(f"MAVProxy never printed {what!r}:\n{log.read_text()[-3000:]}")


@pytest.mark.live
def test_mavproxy_ground_station(tmp_path: Path, mavproxy: Path) -> None:
    """companion-sitl → companion → MAVProxy (--out to this test): MAVProxy sees our HEARTBEAT, fetches our
    parameters (trying FTP first, refused, then PARAM_REQUEST_LIST), sets CMP_ATT_HZ; the ATTITUDE rate follows and
    the value survives a restart of the companion."""
    link, gport, outport = free_port(), free_port(), free_port()
    cfg = _config(tmp_path, gport, gcs=WIRED)
    comp = [str(BIN / "companion"), "run", "--config", str(cfg), "--link", f"udpin:127.0.0.1:{link}", "--no-zenoh",
            "--no-record"]  # fmt: skip
    sim = sitl_cmd("--scenario", "paper", "--link", f"udpout:127.0.0.1:{link}", "--speedup", "3", "--duration", "400",
                   "--seed", "3")  # fmt: skip
    mlog = tmp_path / "mavproxy.log"
    watch = Peer(f"udpin:127.0.0.1:{outport}", 254, 1)  # MAVProxy's --out: what the ground station receives

    def att_step_ms() -> float:
        att: list[int] = []
        while len(att) < 25:
            m = watch.wait(lambda m: _is(m, "ATTITUDE", (1, 197)), "our ATTITUDE through MAVProxy", timeout=40)
            att.append(m.time_boot_ms)
        return float(np.median(np.diff(att[-20:])))

    args = [f"--master=udpin:127.0.0.1:{gport}", f"--out=udpout:127.0.0.1:{outport}", "--target-system=1",
            "--target-component=197", "--no-state"]  # fmt: skip
    try:
        with process(sim, tmp_path / "sitl.log"), _mavproxy(mavproxy, args, mlog, tmp_path / "home") as mpx:
            with process(comp, tmp_path / "companion1.log"):
                _wait_output(mlog, "Detected vehicle 1:197", "our HEARTBEAT seen")
                _wait_output(mlog, f"Received {len(PARAMS)} parameters", "the parameter fetch")
                assert att_step_ms() == pytest.approx(20, abs=2)  # 50 Hz on sensor time
                mpx.stdin.write("param set CMP_ATT_HZ 10\n")
                mpx.stdin.flush()
                _wait_output(mlog, "companion: CMP_ATT_HZ = 10", "our STATUSTEXT for the change")
                watch.skip()
                assert att_step_ms() == pytest.approx(100, abs=2)  # took effect: 10 Hz
                mpx.stdin.write("long USER_1 1\n")  # the filter reset command
                mpx.stdin.flush()
                _wait_output(mlog, "companion: reset: commanded by 255:", "our STATUSTEXT for the reset")
            with process(comp, tmp_path / "companion2.log"):
                # The new process's own HEARTBEAT (not BOOT: its core is up), then its ATTITUDE, not the old one's
                # still in the socket: a fetch sent before it listens is lost (MAVProxy does not repeat it).
                watch.skip()
                watch.wait(lambda m: _is(m, "HEARTBEAT", (1, 197)) and m.system_status != mavlink.MAV_STATE_BOOT,
                           "the restarted companion's HEARTBEAT", timeout=60)  # fmt: skip
                assert att_step_ms() == pytest.approx(100, abs=2)  # survived the restart
                pos = len(mlog.read_text())
                mpx.stdin.write("param fetch CMP_ATT_HZ\n")
                mpx.stdin.flush()
                _wait_output(mlog, "CMP_ATT_HZ = 10.0000000", "the re-read value", since=pos)
        for name in ("companion1.log", "companion2.log"):
            assert "Traceback" not in (tmp_path / name).read_text()
        assert json.loads((tmp_path / "state" / "params.json").read_text())["params"] == {"CMP_ATT_HZ": 10.0}
    finally:
        watch.close()


@pytest.mark.live
def test_replay_of_a_flight_with_parameter_changes_and_a_reset_is_identical(tmp_path: Path) -> None:
    """The ground station changes the ATTITUDE rate and the gyro noise and commands a filter reset during a
    recorded flight: the replay of the recording makes the same changes at the same points (the recording's
    /control/in) and reproduces every ATTITUDE and VISION_POSITION_ESTIMATE bit for bit. Before, replay had no
    ground-station input: 10 Hz live against 50 Hz replayed, and every output after the reset differed."""
    from companion.onboard.config import load_config
    from companion.onboard.gcs import RESET_COMMAND
    from companion.onboard.recording_channels import TOPIC_CONTROL_IN, recorded_outputs
    from companion.record.replay import Replayer

    link, gport = free_port(), free_port()
    cfg, health = _config(tmp_path, gport, gcs=WIRED), tmp_path / "health.json"  # every ATTITUDE to this test
    comp = [str(BIN / "companion"), "run", "--config", str(cfg), "--link", f"udpin:127.0.0.1:{link}", "--no-zenoh",
            "--record-dir", str(tmp_path / "rec"), "--health-file", str(health)]  # fmt: skip
    sim = sitl_cmd("--scenario", "paper", "--link", f"udpout:127.0.0.1:{link}", "--speedup", "2", "--duration", "40",
                   "--seed", "3")  # fmt: skip
    gcs = Peer(f"udpin:127.0.0.1:{gport}", *GCS)
    try:
        with process(comp, tmp_path / "companion.log"), process(sim, tmp_path / "sitl.log") as sp:
            gcs.ever(lambda m: _is(m, "STATUSTEXT", (1, 197)) and "initialized" in m.text, "initialized", timeout=60)
            for _ in range(200):  # 4 s of estimates at 50 Hz first
                gcs.wait(lambda m: _is(m, "ATTITUDE", (1, 197)), "ATTITUDE")
            assert _param(gcs, "CMP_ATT_HZ", lambda: None, 10.0).param_value == 10.0
            assert _param(gcs, "CMP_GYR_NSD", lambda: None, 0.004).param_value == pytest.approx(0.004)
            ack = _command(gcs, RESET_COMMAND, lambda: None, p1=1.0)
            assert ack.result == M.MAV_RESULT_ACCEPTED
            gcs.wait(lambda m: _is(m, "STATUSTEXT", (1, 197)) and "initialized" in m.text, "initialized again",
                     timeout=60)  # fmt: skip
            assert sp.wait(timeout=120) == 0
            time.sleep(0.5)
    finally:
        gcs.close()
    (rec,) = (tmp_path / "rec").glob("*.mcap")
    live = list(recorded_outputs(rec))
    att = [v for t, v in live if t == "ATTITUDE"]
    steps = np.diff([v[0] for v in att])  # time_boot_ms
    assert (steps == 20).sum() > 150 and (steps == 100).sum() > 50  # 50 Hz, then 10 Hz after the change
    out = tmp_path / "replay.mcap"
    res = Replayer(load_config(cfg), progress=False, out_mcap=out).run(rec)
    nav_live = json.loads(health.read_text())["navigator"]
    assert nav_live["filter.reset"] == 1 and res.service.nav.counters["filter.reset"] == 1
    assert list(recorded_outputs(out)) == live  # every field of every output, bit for bit
    controls = _raw_topic(rec, TOPIC_CONTROL_IN)
    assert [c["op"] for c in controls] == ["reset_counter_base", "param", "param", "reset"], controls


def _raw_topic(path: Path, topic: str) -> list[dict]:
    from mcap.reader import make_reader

    from companion.proto import recording_pb2

    with path.open("rb") as f:
        return [json.loads(recording_pb2.RawFrame.FromString(m.data).data)
                for _, _, m in make_reader(f).iter_messages(topics=[topic])]  # fmt: skip


# -- the ground-station link over a radio (in process, a simulated host clock) ------------------------------------
class _Radio:
    """A ground-station endpoint that keeps every frame sent, with the simulated host time it was sent at."""

    def __init__(self, now: list[float]) -> None:
        self.now, self.sent, self.counters = now, [], None

    def send(self, frame: bytes) -> None:
        self.sent.append((self.now[0], bytes(frame)))

    def attach(self, loop) -> None: ...

    def tick(self, now: float) -> None: ...

    def close(self) -> None: ...

    def frames(self) -> list[tuple[float, object]]:
        parser = M.MAVLink(None)
        return [(t, m) for t, f in self.sent for m in parser.parse_buffer(f) or []]


def _radio_service(cfg):
    """A service whose ground station is a :class:`_Radio`; the test moves ``now`` (host time = sensor time)."""
    from companion.onboard.gcs import GroundStation
    from companion.onboard.params import ParamStore
    from companion.onboard.service import CompanionService

    from .test_service import _Autopilot, _Conn

    now = [0.0]
    svc = CompanionService(cfg, _Conn())
    radio = _Radio(now)
    # the simulated host clock of the budget and the host-timed rates
    svc.ground = GroundStation(cfg, ParamStore(cfg), endpoint=radio, clock=lambda: now[0])
    svc.ground.bind(svc)
    return svc, _Autopilot(svc), radio, now


def _statustext_texts(frames) -> dict[int, bytes]:
    """Chunked STATUSTEXT reassembled from raw payload bytes (UTF-8 may be split between chunks): id → text."""
    parts: dict[int, dict[int, bytes]] = {}
    for m in frames:
        buf = bytes(m.get_msgbuf())
        payload = buf[10 : 10 + buf[1]].ljust(54, b"\0")  # MAVLink 2 drops trailing zeros
        parts.setdefault(m.id, {})[m.chunk_seq] = payload[1:51]
    out = {}
    for i, chunks in parts.items():
        text = b""
        for k in range(len(chunks)):
            text += chunks[k].rstrip(b"\0")
            if len(chunks[k].rstrip(b"\0")) < 50:
                assert k == len(chunks) - 1, f"chunk {k} of {i} ends it but more follow"
                break
        else:
            raise AssertionError(f"STATUSTEXT {i} never ends: {chunks}")
        out[i] = text
    return out


def test_ground_station_link_fits_a_radio(tmp_path: Path) -> None:
    """A flood from the autopilot (its 100 Hz RAW_IMU and 400 more frames a second): no simulated second carries
    more than gcs.max_bytes_per_s to the ground station; the autopilot's and our HEARTBEAT and STATUSTEXT all
    pass; our ATTITUDE and estimate come at the ground-station rates on sensor time (the autopilot still gets
    the full rates), with an unbroken sequence; what did not fit is counted."""
    from companion.onboard.config import ServiceConfig
    from sitl.scenarios import make_scenario, simulate

    cfg = ServiceConfig()
    cfg.state_directory = str(tmp_path)
    assert cfg.gcs.max_bytes_per_s == 4000.0 and (cfg.gcs.attitude_hz, cfg.gcs.estimate_hz) == (5.0, 2.0)
    svc, ap, radio, now = _radio_service(cfg)
    ap.feed_bytes(ap.frame(_heartbeat()))
    next_s, n_texts = 1.0, 0
    for t, kind, x in simulate(make_scenario("paper", duration_s=12.0), 0, camera=False).events():
        now[0] = t
        ap.feed(kind, x)
        if kind == 0:
            flood = [M.MAVLink_system_time_message(round(t * 1e6), round(t * 1e3)) for _ in range(4)]
            ap.feed_bytes(b"".join(ap.frame(m) for m in flood))
        if t >= next_s:  # once a simulated second: both HEARTBEATs and a STATUSTEXT from each side
            next_s += 1.0
            ap.feed_bytes(ap.frame(_heartbeat()))
            ap.feed_bytes(ap.frame(M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, f"ap {n_texts}".encode())))
            svc.heartbeat()
            svc.say(f"note {n_texts}")
            n_texts += 1
    assert svc.nav.filter is not None
    frames = radio.frames()
    per_s: dict[int, int] = {}
    for t, f in radio.sent:
        per_s[int(t)] = per_s.get(int(t), 0) + len(f)
    assert max(per_s.values()) <= 4000, per_s
    assert min(v for s, v in per_s.items() if 1 <= s < 11) > 3000, per_s  # the budget is used, not wasted
    c = svc.counters
    assert c["gcs.tx_budget_dropped_forwarded"] > 0
    assert c["gcs.tx_budget_dropped_priority"] == 0

    def of(mtype: str, src: tuple[int, int]) -> list:
        return [m for _, m in frames if _is(m, mtype, src)]

    assert len(of("HEARTBEAT", (1, 1))) == n_texts + 1
    assert [m.text for m in of("STATUSTEXT", (1, 1))] == [f"ap {i}" for i in range(n_texts)]
    ours = {m.text for m in of("STATUSTEXT", (1, 197))}
    assert {f"companion: note {i}" for i in range(n_texts)} <= ours
    beats = [t for t, m in frames if _is(m, "HEARTBEAT", (1, 197))]
    assert len(beats) >= n_texts - 2  # the service beats while healthy (once the filter is up), 1 Hz here
    att = [m.time_boot_ms for m in of("ATTITUDE", (1, 197))]
    span = (att[-1] - att[0]) / 1000
    assert 5 * span - 1 <= len(att) - 1 <= 5 * span + 1 and np.median(np.diff(att)) == 200  # 5 Hz on sensor time
    vpe = [m.usec for m in of("VISION_POSITION_ESTIMATE", (1, 197))]
    assert vpe and 2 * (vpe[-1] - vpe[0]) / 1e6 - 1 <= len(vpe) - 1 <= 2 * (vpe[-1] - vpe[0]) / 1e6 + 1  # 2 Hz
    to_ap = M.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or []
    ap_att = [m.time_boot_ms for m in to_ap if m.get_type() == "ATTITUDE"]
    assert np.median(np.diff(ap_att)) == pytest.approx(20, abs=1)  # the autopilot: outputs.attitude_hz, 50 Hz
    # Our frames have their own sequence here: its only gaps are frames the budget dropped (a few of the rated
    # ones, when the filter's start-up STATUSTEXTs fill the second), not the 45 of 50 ATTITUDE left to the autopilot
    ours = [m for _, m in frames if m.get_srcComponent() == 197]
    gaps = sum((b.get_seq() - a.get_seq() - 1) % 256 for a, b in itertools.pairwise(ours))
    assert gaps == c["gcs.tx_budget_dropped_own"] <= 0.02 * len(ours)


def test_answers_to_our_commands_stay_off_the_ground_station_link(tmp_path: Path) -> None:
    """Our SET_MESSAGE_INTERVAL requests to the autopilot and its COMMAND_ACKs to component 197 are not sent to
    the ground station (counted); an ACK to the ground station itself is forwarded."""
    from companion.onboard.config import ServiceConfig

    cfg = ServiceConfig()
    cfg.state_directory = str(tmp_path)
    svc, ap, radio, _ = _radio_service(cfg)
    ap.feed_bytes(ap.frame(_heartbeat()))
    svc.request_streams()
    sent_to_ap = M.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or []
    assert any(m.get_type() == "COMMAND_LONG" for m in sent_to_ap)  # the requests went to the autopilot
    interval = M.MAV_CMD_SET_MESSAGE_INTERVAL
    for _ in range(3):
        ap.feed_bytes(ap.frame(M.MAVLink_command_ack_message(interval, M.MAV_RESULT_ACCEPTED, 0, 0, 1, 197)))
    ap.feed_bytes(ap.frame(M.MAVLink_command_ack_message(interval, M.MAV_RESULT_ACCEPTED, 0, 0, *GCS)))
    got = [m for _, m in radio.frames()]
    assert not any(m.get_type() == "COMMAND_LONG" for m in got)
    acks = [m for m in got if m.get_type() == "COMMAND_ACK"]
    assert [(m.target_system, m.target_component) for m in acks] == [GCS]
    assert svc.counters["gcs.fwd_for_us"] == 3 and svc.counters["gcs.own_autopilot_only"] >= 2


@pytest.mark.parametrize("length", [30, 130, 150, 400], ids=["short", "long", "whole_chunks", "too_long"])
def test_long_statustext_goes_in_chunks(tmp_path: Path, length: int) -> None:
    """A STATUSTEXT longer than 50 bytes goes to the autopilot and to the ground station as MAVLink 2 chunks
    (one id, chunk_seq 0, 1, ..., ended by a shorter chunk) that reassemble to the whole text, UTF-8 included;
    one that fits is one message with id 0; beyond six chunks the text is cut."""
    from companion.onboard.config import ServiceConfig
    from companion.onboard.status import MAX_STATUSTEXT_CHUNKS

    cfg = ServiceConfig()
    cfg.state_directory = str(tmp_path)
    svc, ap, radio, _ = _radio_service(cfg)
    ap.feed_bytes(ap.frame(_heartbeat()))
    head = "companion: filter σ "  # a two-byte character, and the rest ASCII
    text = head + "".join(chr(ord("a") + i % 26) for i in range(length - len(head.encode())))
    assert len(text.encode()) == length
    svc.conn.sink.buf.clear()
    svc.say(text[len("companion: ") :], M.MAV_SEVERITY_WARNING)
    to_ap = [m for m in M.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or [] if m.get_type() == "STATUSTEXT"]
    to_gcs = [m for _, m in radio.frames() if _is(m, "STATUSTEXT", (1, 197))]
    for msgs in (to_ap, to_gcs):
        assert all(m.severity == M.MAV_SEVERITY_WARNING for m in msgs)
        if length <= 50:
            assert len(msgs) == 1 and msgs[0].id == 0 and msgs[0].text == text.encode().decode("ascii", "replace")
            continue
        assert len({m.id for m in msgs}) == 1 and msgs[0].id != 0
        assert [m.chunk_seq for m in msgs] == list(range(len(msgs)))
        (whole,) = _statustext_texts(msgs).values()
        if length < 50 * MAX_STATUSTEXT_CHUNKS:
            assert whole.decode() == text
        else:
            assert len(msgs) == MAX_STATUSTEXT_CHUNKS and text.startswith(whole.decode())
    svc.say("another " + "x" * 60)
    ids = {m.id for m in M.MAVLink(None).parse_buffer(bytes(svc.conn.sink.buf)) or [] if m.get_type() == "STATUSTEXT"}
    assert len(ids - {0}) == (2 if length > 50 else 1)  # a new id for the next long text


def test_ground_station_heartbeat_rate_tolerates_timer_jitter(tmp_path: Path) -> None:
    """HEARTBEAT at gcs.heartbeat_hz on host time: a 1 Hz timer a little early or late keeps 1 Hz (none halved),
    an extra one in between is left to the autopilot alone (counted)."""
    from companion.onboard.config import ServiceConfig

    cfg = ServiceConfig()
    cfg.state_directory = str(tmp_path)
    svc, _ap, radio, now = _radio_service(cfg)
    beat = M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 3, 3)
    times = [0.0, 0.97, 1.5, 2.02, 2.96, 4.0, 4.95, 6.03]
    for t in times:
        now[0] = t
        svc.ground.own(beat)
    sent = [t for t, m in radio.frames() if _is(m, "HEARTBEAT", (1, 197))]
    assert sent == [t for t in times if t != 1.5]
    assert svc.counters["gcs.own_decimated"] == 1
