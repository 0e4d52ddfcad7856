"""The autopilot link's UDP receive buffer (companion/adapters/mavlink_io.py): asked for, read back, reported in
health, a kernel cap warned about and never fatal, and the kernel's drops counted."""

from __future__ import annotations

import logging
import socket
from pathlib import Path

import pytest

from companion.adapters import mavlink_io
from companion.adapters.mavlink_io import mavlink, open_link, set_receive_buffer, udp_drops
from companion.onboard.config import ConfigError, config_from_dict, load_config
from companion.onboard.service import CompanionService

from .e2e_util import free_port

RMEM_MAX = Path("/proc/sys/net/core/rmem_max")
pytestmark = pytest.mark.skipif(not RMEM_MAX.exists(), reason="Linux /proc/sys/net/core/rmem_max needed")


def _rmem_max() -> int:
    return int(RMEM_MAX.read_text())


@pytest.fixture
def udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    yield s
    s.close()


def test_granted_within_rmem_max_is_logged_not_warned(udp, caplog) -> None:
    want = min(mavlink_io.UDP_RCVBUF_BYTES, _rmem_max())
    with caplog.at_level(logging.INFO, logger="companion"):
        r = set_receive_buffer(udp, want)
    assert r == {"requested": want, "granted": 2 * want, "capped": False}  # Linux doubles it for its bookkeeping
    assert udp.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) == 2 * want
    assert [rec.levelname for rec in caplog.records] == ["INFO"]
    assert f"{2 * want // 1024} KiB" in caplog.text


def test_capped_by_the_kernel_is_a_warning_naming_the_sysctl(udp, caplog) -> None:
    want = 2 * _rmem_max()  # more than the kernel grants an unprivileged SO_RCVBUF
    with caplog.at_level(logging.INFO, logger="companion"):
        r = set_receive_buffer(udp, want)
    assert r["capped"] and r["requested"] == want and r["granted"] == 2 * _rmem_max()
    (rec,) = caplog.records
    assert rec.levelname == "WARNING"
    assert f"net.core.rmem_max = {_rmem_max()}" in rec.getMessage()
    assert f"sysctl -w net.core.rmem_max={want}" in rec.getMessage()


def test_a_refused_setsockopt_is_not_fatal(caplog) -> None:
    class Refusing:
        def setsockopt(self, *a) -> None:
            raise PermissionError("not allowed")

        def getsockopt(self, *a) -> int:
            return 212992

    with caplog.at_level(logging.WARNING, logger="companion"):
        r = set_receive_buffer(Refusing(), 4 << 20)  # type: ignore[arg-type]
    assert r == {"requested": 4 << 20, "granted": 212992, "capped": True}
    assert "sysctl -w net.core.rmem_max" in caplog.text


def test_open_link_udp_asks_for_the_buffer_and_keeps_what_was_granted() -> None:
    want = min(mavlink_io.UDP_RCVBUF_BYTES, _rmem_max())
    conn = open_link(f"udpin:127.0.0.1:{free_port()}", 1, 197, rcvbuf_bytes=want)
    try:
        assert conn.rcvbuf == {"requested": want, "granted": 2 * want, "capped": False}
        assert conn.port.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) == 2 * want
    finally:
        conn.close()
    conn = open_link(f"udpin:127.0.0.1:{free_port()}", 1, 197, rcvbuf_bytes=0)  # 0: the kernel's default
    try:
        assert conn.rcvbuf is None
    finally:
        conn.close()


def test_open_link_tcp_leaves_the_buffer_alone() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        conn = open_link(f"tcp:127.0.0.1:{server.getsockname()[1]}", 1, 197)
        try:
            assert conn.rcvbuf is None
        finally:
            conn.close()


def test_udp_drops_counts_what_a_full_buffer_lost(udp) -> None:
    udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the smallest buffer: a handful of datagrams
    assert udp_drops(udp) == 0
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = mavlink.MAVLink_raw_imu_message(1, 1, 2, 3, 4, 5, 6, 7, 8, 9).pack(enc)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for _ in range(200):
            tx.sendto(frame, udp.getsockname())
    udp.setblocking(False)
    held = 0
    with pytest.raises(BlockingIOError):
        while True:
            udp.recv(512)
            held += 1
    assert 0 < held < 200
    assert udp_drops(udp) == 200 - held
    udp.close()
    assert udp_drops(udp) is None  # a closed socket: nothing to report, no exception


def test_service_health_reports_the_buffer_and_the_drops() -> None:
    cfg = load_config(None)
    cfg.link.url = f"udpin:127.0.0.1:{free_port()}"
    cfg.link.udp_rcvbuf_bytes = min(cfg.link.udp_rcvbuf_bytes, _rmem_max())
    conn = open_link(cfg.link.url, 1, 197, rcvbuf_bytes=cfg.link.udp_rcvbuf_bytes)
    try:
        h = CompanionService(cfg, conn).health()["link"]
    finally:
        conn.close()
    want = cfg.link.udp_rcvbuf_bytes
    assert h == {
        "url": cfg.link.url,
        "up": True,
        "rcvbuf_bytes": 2 * want,
        "rcvbuf_requested_bytes": want,
        "rcvbuf_capped": False,
        "udp_drops": 0,
        "udp_peer": None,  # no autopilot followed yet: nobody is answered
        "udp_rx_other": 0,
        "udp_tx_no_peer": 0,
        "udp_tx_errors": 0,
        "udp_peer_moves": 0,
    }
    assert CompanionService(cfg).health()["link"] == {"url": cfg.link.url, "up": False}  # no link open yet


def test_config_default_and_validation() -> None:
    assert load_config(None).link.udp_rcvbuf_bytes == 4 * 1024 * 1024
    assert load_config(Path(__file__).resolve().parents[1] / "config" / "companion.toml").link.udp_rcvbuf_bytes == (
        4 * 1024 * 1024
    )
    assert config_from_dict({"link": {"udp_rcvbuf_bytes": 0}}).link.udp_rcvbuf_bytes == 0
    for bad in (-1, 100, 2**31):
        with pytest.raises(ConfigError, match=r"link\.udp_rcvbuf_bytes"):
            config_from_dict({"link": {"udp_rcvbuf_bytes": bad}})
    with pytest.raises(ConfigError, match=r"link\.udp_rcvbuf_bytes"):
        config_from_dict({"link": {"udp_rcvbuf_bytes": 4.0e6}})


def _pending(socks: list[socket.socket]) -> int:
    """How many of ``socks`` have a datagram waiting."""
    n = 0
    for s in socks:
        try:
            s.recv(65535, socket.MSG_DONTWAIT | socket.MSG_PEEK)
            n += 1
        except BlockingIOError:
            pass
    return n


def _drain(s: socket.socket) -> list:
    parser = mavlink.MAVLink(None)
    out = []
    while True:
        try:
            out += parser.parse_buffer(s.recv(65535, socket.MSG_DONTWAIT)) or []
        except BlockingIOError:
            return out


def _read_all(svc: CompanionService) -> None:
    """What the event loop does while the socket is readable (pymavlink returns None after line noise)."""
    for _ in range(1000):
        if _pending([svc.conn.port]) == 0 and not svc.conn.mav.buf_len():
            return
        svc.link.read_available()


def test_udpin_link_answers_only_the_autopilot_it_follows() -> None:
    """Every local process may send to the udpin autopilot link; only the address whose HEARTBEAT the service
    follows gets our frames. A second sender of the same HEARTBEAT is not followed while the autopilot is heard; an
    autopilot back from a new source port (a link drop) is, from its first frame once the old address is silent."""
    cfg = load_config(None)
    cfg.link.url = f"udpin:127.0.0.1:{free_port()}"
    conn = open_link(cfg.link.url, 1, 197, rcvbuf_bytes=min(cfg.link.udp_rcvbuf_bytes, _rmem_max()))
    host, port = conn.port.getsockname()
    now = [100.0]
    conn.clock = lambda: now[0]
    silent_s = getattr(conn, "PEER_SILENT_S", 1.0)
    svc = CompanionService(cfg, conn)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    socks: list[socket.socket] = []

    def sock() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        return s

    try:
        ap = sock()
        ap.sendto(hb.pack(enc), (host, port))
        strangers = [sock() for _ in range(200)]
        for s in strangers:
            s.sendto(b"\x00", (host, port))
        spoof = sock()
        spoof.sendto(hb.pack(enc), (host, port))  # the autopilot's system id, from another port
        strangers.append(spoof)
        _read_all(svc)
        svc.say("hello")
        got = _drain(ap)
        assert {m.get_type() for m in got} >= {"COMMAND_LONG", "STATUSTEXT"}  # stream requests on the first HEARTBEAT
        assert _pending(strangers) == 0  # pymavlink's UDP server: every one of the 201 had our frames
        link = svc.health()["link"]
        assert link["udp_peer"] == "{}:{}".format(*ap.getsockname()) and link["udp_rx_other"] == 201
        assert svc.counters["link.heartbeat_other_address"] == 1
        # the autopilot drops out and comes back from a new port: followed once the old address is silent
        ap.close()
        back = sock()
        back.sendto(hb.pack(enc), (host, port))
        now[0] += silent_s / 2
        _read_all(svc)
        svc.say("still the old address")
        assert _drain(back) == [] and svc.counters["link.heartbeat_other_address"] == 2
        now[0] += silent_s
        back.sendto(mavlink.MAVLink_raw_imu_message(1_000_000, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(enc), (host, port))
        _read_all(svc)  # its first frame moves the link, HEARTBEAT or not: an "IMU gap" STATUSTEXT reaches it
        svc.say("again")
        assert [m.text for m in _drain(back) if m.get_type() == "STATUSTEXT"] == ["companion: again"]
        assert svc.health()["link"]["udp_peer_moves"] == 1 and _pending(strangers) == 0
    finally:
        conn.close()
        for s in socks:
            s.close()
