"""pymavlink's links set up once: MAVLink 2 must be selected before ``pymavlink.mavutil`` is first imported (the
dialect alone, for building and parsing frames without a link, is :mod:`companion.adapters.mavlink_dialect`).

UDP receive buffer: a UDP socket holds what its reader has not read yet up to SO_RCVBUF, then the kernel drops
datagrams without a word. Linux's default (net.core.rmem_default, 212,992 bytes, charged per datagram with its
bookkeeping) holds about 256 RAW_IMU datagrams: 0.64 s of a 400 Hz IMU, so a service that the scheduler leaves out
for longer loses samples. :func:`open_link` asks for ``rcvbuf_bytes`` (4 MiB) on UDP links; the kernel grants at
most net.core.rmem_max (212,992 bytes on a stock kernel; raise it with ``sysctl -w net.core.rmem_max=4194304``, or
in /etc/sysctl.d/). What was granted is logged and kept as ``conn.rcvbuf``; a cap is a warning, never a failure.

A ``udpin`` link answers one address, the autopilot's (:class:`AutopilotUdp`), not everyone who ever sent it a
datagram as pymavlink's UDP server does.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import socket
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from companion.adapters.mavlink_dialect import mavlink

__all__ = [
    "NET_SCHEMES", "UDP_RCVBUF_BYTES", "AutopilotUdp", "check_link_url", "mavlink", "mavutil", "open_link",
    "set_receive_buffer", "udp_drops",
]  # fmt: skip

log = logging.getLogger("companion")

UDP_RCVBUF_BYTES = 4 * 1024 * 1024  # asked for on UDP links: 25 s of a 400 Hz RAW_IMU stream on Linux
RMEM_MAX = Path("/proc/sys/net/core/rmem_max")


def _rmem_max() -> int | None:
    with contextlib.suppress(OSError, ValueError):
        return int(RMEM_MAX.read_text())
    return None


def set_receive_buffer(sock: socket.socket, want: int) -> dict:
    """Ask for a ``want``-byte SO_RCVBUF on ``sock`` and read back what the kernel granted. Returns
    ``{"requested": want, "granted": bytes, "capped": bool}`` (``granted`` as getsockopt reports it: Linux
    doubles the value set, for its bookkeeping, after capping it at net.core.rmem_max). Logs the result; a
    kernel that caps the request is a warning naming the sysctl, never an error."""
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
    granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    capped = granted < want * (2 if sys.platform.startswith("linux") else 1)
    if capped:
        rmem = _rmem_max()
        log.warning(
            "UDP receive buffer: asked for %d KiB, the kernel granted %d KiB (net.core.rmem_max = %s): a stall of "
            "the service loses datagrams sooner; raise it with sysctl -w net.core.rmem_max=%d",
            want // 1024,
            granted // 1024,
            "?" if rmem is None else rmem,
            want,
        )
    else:
        log.info("UDP receive buffer %d KiB (asked for %d KiB)", granted // 1024, want // 1024)
    return {"requested": want, "granted": granted, "capped": capped}


def udp_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped on ``sock`` because its receive buffer was full (the ``drops`` column of
    /proc/net/udp, found by the socket's inode); None where that is not available."""
    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
    except (OSError, ValueError):
        return None
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        with contextlib.suppress(OSError), open(table) as f:
            next(f, None)  # header
            for line in f:
                fields = line.split()
                if len(fields) >= 13 and fields[9] == inode:
                    return int(fields[12])
    return None


class AutopilotUdp(mavutil.mavudp):
    """A listening (``udpin``) autopilot link that sends to one address: the autopilot's.

    pymavlink's UDP server sends every frame to every address it has heard from since it opened: any local process
    that sends it one datagram gets the whole estimate stream, and a thousand of them turn every write into a
    thousand (the service then falls seconds behind its input). Here the service names the address to answer with
    :meth:`follow`, for the HEARTBEAT of the autopilot it follows; until then nothing is sent (``tx_no_peer``).
    Nothing is kept per sender. The link moves to another address only when a frame of the followed autopilot
    (its system, component 1) comes from there while the followed address has been silent for ``PEER_SILENT_S``:
    an autopilot back from a new source port after a link drop is answered from its first frame, a process that
    repeats its HEARTBEAT while it streams (at tens of hertz at least) is not.
    """

    PEER_SILENT_S = 0.2

    def __init__(self, device: str, source_system: int, source_component: int) -> None:
        super().__init__(device, input=True, source_system=source_system, source_component=source_component)
        self.init_peer()

    def init_peer(self) -> None:
        self.peer: tuple[str, int] | None = None  # the address we answer
        self.peer_system: int | None = None  # the system id of the autopilot there
        self.peer_heard = -math.inf  # host monotonic time of its latest datagram
        self.rx_addr: tuple[str, int] | None = None  # the source of the datagram the latest message came in
        self.rx_other = 0  # datagrams from other addresses while a peer is followed
        self.tx_no_peer = 0  # frames not sent: no autopilot followed yet
        self.tx_errors = 0
        self.peer_moves = 0
        self.clock = time.monotonic

    def recv(self, n=None) -> bytes:
        try:
            data, addr = self.port.recvfrom(65535)
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return b""
            raise
        self.rx_addr = addr
        if addr == self.peer:
            self.peer_heard = self.clock()
        elif self.peer is not None:
            self.rx_other += 1
        return data

    def recv_msg(self):
        """pymavlink's, except that frames the parser still holds from the last datagram come out before the next
        datagram is read, so ``rx_addr`` is the address the returned message came from."""
        self.pre_message()
        m = self.mav.parse_char(b"") if self.mav.buf_len() else None
        if m is None:
            s = self.recv()
            if s and self.first_byte:
                self.auto_mavlink_version(s)
            m = self.mav.parse_char(s)
        if m is not None:
            if (
                self.rx_addr != self.peer
                and self.peer is not None
                and m.get_srcComponent() == 1
                and m.get_srcSystem() == self.peer_system
            ):
                self._move()  # the autopilot's own traffic from a new address
            self.post_message(m)
        return m

    def _move(self) -> bool:
        addr, now = self.rx_addr, self.clock()
        if addr is None or (self.peer is not None and now - self.peer_heard < self.PEER_SILENT_S):
            return False
        if self.peer is not None:
            self.peer_moves += 1
            log.warning("autopilot link: %s:%d silent, answering %s:%d now", *self.peer, *addr)
        else:
            log.info("autopilot link: answering %s:%d", *addr)
        self.peer, self.peer_heard = addr, now
        return True

    def follow(self, system: int) -> bool:
        """Answer the sender of the message just read, the HEARTBEAT of autopilot ``system`` that the service
        follows; False (nothing changed) when another address is answered and was heard within ``PEER_SILENT_S``."""
        if self.rx_addr != self.peer and not self._move():
            return False
        self.peer_system = system
        return True

    def from_peer(self) -> bool:
        """The message just read came from the autopilot's address."""
        return self.peer is not None and self.rx_addr == self.peer

    def write(self, buf) -> None:
        if self.peer is None:
            self.tx_no_peer += 1
            return
        try:
            self.port.sendto(buf, self.peer)
        except OSError:  # as pymavlink: a full or refused socket is no reason to stop; counted
            self.tx_errors += 1

    def peer_health(self) -> dict:
        p = self.peer
        return {"udp_peer": None if p is None else f"{p[0]}:{p[1]}", "udp_rx_other": self.rx_other,
                "udp_tx_no_peer": self.tx_no_peer, "udp_tx_errors": self.tx_errors,
                "udp_peer_moves": self.peer_moves}  # fmt: skip


NET_SCHEMES = ("udpout:", "udpin:", "udp:", "tcpin:", "tcp:")  # pymavlink's network links


def check_link_url(url: str, device_must_exist: bool = True) -> None:
    """A link URL as pymavlink spells it, checked before it is opened (by the service and by the simulator): a
    network link's HOST:PORT, resolvable, or a serial device (``/dev/ttyUSB0``, ``/dev/ttyUSB0,921600``) that exists
    unless ``device_must_exist`` is off (a daemon waits for its device). Raises ``ValueError`` with one line."""
    if url.startswith(NET_SCHEMES):
        scheme, hostport = url.split(":", 1)
        host, _, port = hostport.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"bad link {url!r}: expected {scheme}:HOST:PORT")
        try:
            socket.getaddrinfo(host, int(port), socket.AF_INET)
        except OSError as e:
            raise ValueError(f"bad link {url!r}: cannot resolve {host!r} ({e})") from None
    elif device_must_exist and not os.path.exists(url.split(",", 1)[0]):
        raise ValueError(f"bad link {url!r}: neither udpout:/udpin:/tcp:/tcpin:HOST:PORT nor an existing serial device")


def open_link(
    url: str, source_system: int, source_component: int, baud: int = 921600, rcvbuf_bytes: int = UDP_RCVBUF_BYTES
) -> mavutil.mavfile:
    """Open a link as pymavlink spells it: ``udpin:HOST:PORT``, ``udpout:``, ``tcp:``, ``tcpin:``, or a serial
    device (``/dev/ttyUSB0`` or ``/dev/ttyUSB0,921600``). Raises ``ValueError`` with one clear line. On a UDP link
    asks for an ``rcvbuf_bytes`` receive buffer (0: the kernel's default) and keeps what was granted as
    ``conn.rcvbuf`` (see :func:`set_receive_buffer`; None on other links)."""
    check_link_url(url, device_must_exist=False)
    if "," in url and not url.startswith(("udp", "tcp")):
        url, b = url.rsplit(",", 1)
        try:
            baud = int(b)
        except ValueError:
            raise ValueError(f"bad baud rate in link {url},{b}") from None
    try:
        # One connection attempt and no pymavlink auto-reconnect: its reconnect loop blocks (sleeps) inside recv.
        # The service owns reconnection instead, from its event loop.
        if url.startswith(("udpin:", "udp:")):  # pymavlink's udp: listens too
            conn = AutopilotUdp(url.partition(":")[2], source_system, source_component)
        else:
            conn = mavutil.mavlink_connection(
                url,
                source_system=source_system,
                source_component=source_component,
                baud=baud,
                autoreconnect=False,
                retries=0,
            )
    except Exception as e:  # pymavlink raises a variety of OSError/serial exceptions
        raise ValueError(f"cannot open link {url!r}: {e}") from None
    conn.mav.robust_parsing = True  # bad frames come back as BAD_DATA instead of raising
    conn.rcvbuf = None
    if isinstance(conn, mavutil.mavudp) and rcvbuf_bytes > 0:
        conn.rcvbuf = set_receive_buffer(conn.port, rcvbuf_bytes)
    return conn
