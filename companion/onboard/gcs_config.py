"""Settings of the ground-station link, MAVLink signing and the MAVLink diagnostics (``[gcs]``, ``[signing]``,
``[diagnostics]`` in config/companion.toml). Plain dataclasses: no pymavlink import at configuration time."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from companion.onboard.tomlconf import ConfigError

# udpout/udpin/tcp/tcpin:HOST:PORT as pymavlink spells them, or a serial device (a telemetry radio on USB).
_NET_URL = re.compile(r"(udpout|udpin|tcp|tcpin):([^:\s]+):(\d{1,5})")
PARAM_ENCODINGS = ("auto", "c_cast", "bytewise")


@dataclass
class GcsConfig:
    """The ground-station endpoint: forwards the autopilot's stream and our own messages, relays the ground
    station's traffic to the autopilot (as MAVProxy --out or mavlink-router do)."""

    # Off by default: it opens a command path into the autopilot, and the default autopilot link already listens on
    # 127.0.0.1:14550 (a ground station's usual port), so the default endpoint is 14551 on this host.
    enabled: bool = False
    url: str = "udpout:127.0.0.1:14551"  # udpout:, udpin:, tcpin:, tcp: HOST:PORT, or a serial device
    baud: int = 57600  # serial only (telemetry radio) [bit/s]
    forward_autopilot: bool = True  # the autopilot's frames to the ground station, byte for byte
    relay_to_autopilot: bool = True  # the ground station's frames to the autopilot, byte for byte
    max_queue_kb: float = 64.0  # TCP/serial: frames that do not fit behind this many KiB waiting are dropped [KiB]
    peer_timeout_s: float = 10.0  # udpin: a ground station not heard for this long gets no more frames [s]
    # Bytes in any one second sent to the ground station, signatures included; 0 = no limit. The default fits a
    # 57600-baud SiK radio (5760 B/s raw) with headroom. Forwarded autopilot frames get at most 75 % of it; what
    # does not fit is dropped and counted (gcs.tx_budget_dropped*), HEARTBEAT, STATUSTEXT, PARAM_VALUE and
    # COMMAND_ACK first in line.
    max_bytes_per_s: float = 4000.0
    # Our own messages on this link, at most at these rates (the autopilot link gets the full outputs); 0 = none.
    attitude_hz: float = 5.0  # ATTITUDE [Hz]
    estimate_hz: float = 2.0  # VISION_POSITION_ESTIMATE, VISION_SPEED_ESTIMATE, ODOMETRY, each [Hz]
    heartbeat_hz: float = 1.0  # HEARTBEAT [Hz]
    # INT32 parameters in PARAM_VALUE/PARAM_SET: "c_cast" (ArduPilot: the integer as a float), "bytewise" (PX4: the
    # integer's bytes in the float), "auto" = bytewise when the autopilot's HEARTBEAT says PX4, else c_cast.
    param_encoding: str = "auto"
    # Without signing, PARAM_SET and commands are carried out only from these "SYS:COMP" (or "SYS", any component)
    # identities, and over a udpin autopilot link only from the autopilot's address. QGroundControl and Mission
    # Planner are 255:190, MAVProxy 255:230. With signing on, a good signature is required instead.
    ground_station_ids: list[str] = field(default_factory=lambda: ["255"])


@dataclass
class SigningConfig:
    """MAVLink 2 signing. The key file holds the 32-byte secret key, either as 32 raw bytes or as 64 hex digits
    (e.g. MAVProxy's ``signing setup PASSPHRASE`` key is ``printf %s PASSPHRASE | sha256sum``)."""

    enabled: bool = False
    key_file: str = ""
    gcs: bool = True  # sign what goes to the ground station, reject unsigned/badly signed frames from it
    autopilot: bool = False  # the same on the autopilot link (the autopilot must have the same key)
    # Accepted unsigned on a signing link (ArduPilot accepts RADIO_STATUS unsigned too: SiK radios cannot sign).
    allow_unsigned: list[str] = field(default_factory=lambda: ["RADIO_STATUS"])


@dataclass
class DiagnosticsConfig:
    """NAMED_VALUE_FLOAT (ArduPilot logs them as NVAL) and STATUSTEXT state changes."""

    named_value_hz: float = 1.0  # CMP_HDGSD, CMP_VISINL, CMP_VISNIS, CMP_GPSNIS at this rate; 0 = off [Hz]
    vision_lost_s: float = 5.0  # vision fused before but not for this long (sensor time): announced as lost [s]


def parse_ids(ids: list[str]) -> frozenset[tuple[int, int | None]]:
    """``["255", "250:190"]`` → {(255, None), (250, 190)} (None: any component). Raises ValueError naming the
    entry."""
    out = set()
    for entry in ids:
        m = re.fullmatch(r"(\d{1,3})(?::(\d{1,3}|\*))?", str(entry).strip())
        if m is None or not 1 <= int(m.group(1)) <= 255 or (m.group(2) not in (None, "*") and int(m.group(2)) > 255):
            raise ValueError(f"{entry!r} is not SYS or SYS:COMP (system 1..255, component 0..255)")
        out.add((int(m.group(1)), None if m.group(2) in (None, "*") else int(m.group(2))))
    return frozenset(out)


def _host_port(url: str) -> tuple[str, str, int] | None:
    m = _NET_URL.fullmatch(url)
    return (m.group(1), m.group(2), int(m.group(3))) if m else None


def validate(cfg: Any) -> None:
    """Check the ``gcs`` and ``signing`` tables of a ServiceConfig beyond their numbers' ranges (those are in
    companion/onboard/config_schema.py); raises ConfigError."""
    g, s = cfg.gcs, cfg.signing
    hp = _host_port(g.url)
    if hp is None and not g.url.startswith("/dev/"):
        raise ConfigError(f"'gcs.url' {g.url!r} must be udpout:|udpin:|tcp:|tcpin:HOST:PORT or a serial /dev/ device")
    if hp is not None and not 0 < hp[2] < 65536:
        raise ConfigError(f"'gcs.url' port must be 1..65535 (got {hp[2]})")
    link = _host_port(cfg.link.url.replace("udp:", "udpin:", 1) if cfg.link.url.startswith("udp:") else cfg.link.url)
    # Our own frames sent into our own autopilot socket would be forwarded again, and again.
    udp_both = hp is not None and link is not None and hp[0].startswith("udp") and link[0].startswith("udp")
    if g.enabled and udp_both and hp[2] == link[2] and (hp[1] == link[1] or "0.0.0.0" in (hp[1], link[1])):
        raise ConfigError(f"'gcs.url' {g.url!r} and 'link.url' {cfg.link.url!r} must not use the same UDP port")
    if g.param_encoding not in PARAM_ENCODINGS:
        choices = ", ".join(PARAM_ENCODINGS)
        raise ConfigError(f"'gcs.param_encoding' must be one of {choices} (got {g.param_encoding!r})")
    try:
        parse_ids(g.ground_station_ids)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"'gcs.ground_station_ids': {e}") from None
    if s.enabled and not s.key_file:
        raise ConfigError("'signing.key_file' is required when 'signing.enabled' is true")
    if s.allow_unsigned:
        from companion.adapters.mavlink_dialect import mavlink

        names = {c.msgname for c in mavlink.mavlink_map.values()}
        for n in s.allow_unsigned:
            if n not in names:
                raise ConfigError(f"'signing.allow_unsigned': {n!r} is not a MAVLink message name")
