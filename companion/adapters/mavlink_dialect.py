"""The MAVLink dialect every frame of ours is built and parsed with (ArduPilot's, MAVLink 2), without pymavlink's
links: ``pymavlink.mavutil`` loads two more whole dialects of its own, which only a link needs
(:mod:`companion.adapters.mavlink_io`), not a replay."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["mavlink"]
