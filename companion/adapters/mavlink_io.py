"""pymavlink set up once: MAVLink 2 must be selected before pymavlink is first imported."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["mavlink", "mavutil", "open_link"]


def open_link(url: str, source_system: int, source_component: int, baud: int = 921600) -> mavutil.mavfile:
    """Open a link as pymavlink spells it: ``udpin:HOST:PORT``, ``udpout:``, ``tcp:``, ``tcpin:``, or a serial
    device (``/dev/ttyUSB0`` or ``/dev/ttyUSB0,921600``). Raises ``ValueError`` with one clear line."""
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
    return conn
