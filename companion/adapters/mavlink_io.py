"""pymavlink set up once: MAVLink 2 must be selected before pymavlink is first imported.

UDP receive buffer: a UDP socket holds what its reader has not read yet up to SO_RCVBUF, then the kernel drops
datagrams without a word. Linux's default (net.core.rmem_default, 212,992 bytes, charged per datagram with its
bookkeeping) holds about 256 RAW_IMU datagrams: 0.64 s of a 400 Hz IMU, so a service that the scheduler leaves out
for longer loses samples. :func:`open_link` asks for ``rcvbuf_bytes`` (4 MiB) on UDP links; the kernel grants at
most net.core.rmem_max (212,992 bytes on a stock kernel; raise it with ``sysctl -w net.core.rmem_max=4194304``, or
in /etc/sysctl.d/). What was granted is logged and kept as ``conn.rcvbuf``; a cap is a warning, never a failure.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["UDP_RCVBUF_BYTES", "mavlink", "mavutil", "open_link", "set_receive_buffer", "udp_drops"]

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


def open_link(
    url: str, source_system: int, source_component: int, baud: int = 921600, rcvbuf_bytes: int = UDP_RCVBUF_BYTES
) -> mavutil.mavfile:
    """Open a link as pymavlink spells it: ``udpin:HOST:PORT``, ``udpout:``, ``tcp:``, ``tcpin:``, or a serial
    device (``/dev/ttyUSB0`` or ``/dev/ttyUSB0,921600``). Raises ``ValueError`` with one clear line. On a UDP link
    asks for an ``rcvbuf_bytes`` receive buffer (0: the kernel's default) and keeps what was granted as
    ``conn.rcvbuf`` (see :func:`set_receive_buffer`; None on other links)."""
    if "," in url and not url.startswith(("udp", "tcp")):
        url, b = url.rsplit(",", 1)
        try:
            baud = int(b)
        except ValueError:
            raise ValueError(f"bad baud rate in link {url},{b}") from None
    try:
        # One connection attempt and no pymavlink auto-reconnect: its reconnect loop blocks (sleeps) inside recv.
        # The service owns reconnection instead, from its event loop.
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
