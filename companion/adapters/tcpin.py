"""pymavlink's TCP server link (``tcpin:``) as the service needs it: pymavlink accepts a client inside ``recv``
and swaps ``conn.fd`` to it, but never notices that the client has gone (it reads the dead socket's EOF for
ever instead of listening again)."""

from __future__ import annotations

import socket
import sys


def client_closed(conn) -> bool:
    """True when ``conn`` is a tcpin link whose accepted client has closed (EOF) or reset the connection."""
    sock = getattr(conn, "port", None)
    mavutil = sys.modules.get("pymavlink.mavutil")  # not loaded: no link was opened, so none is a tcpin link
    if mavutil is None or not isinstance(conn, mavutil.mavtcpin) or not isinstance(sock, socket.socket):
        return False
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True
