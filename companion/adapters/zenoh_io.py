"""Zenoh sessions as docs/design.md §5 sets them up: peer mode, explicit endpoints, multicast scouting off by default.

The service listens on ``tcp/127.0.0.1:7447``; workers and the simulator connect to it. A fleet router is a
configuration change (``connect`` to the router's endpoint), not a code change.

Shared memory is off unless asked for (``shared_memory``). Zenoh 1.x enables it by default
(``transport/shared_memory/enabled``) and then copies every message of 3 KiB or more into a 16 MiB pool of the
sender's (``transport_optimization``), which each receiving process on the host maps: 17 MB of resident memory in
the receiver for messages that would have cost a few KiB each. A link uses shared memory only when both of its
sessions enable it, so one session with it off keeps every link of its own off it (and the peer then allocates no
pool for that link). The simulator's 300 KiB camera images to the camera worker are worth it (loopback median
0.7 ms against 1.3 ms over TCP); the service's track messages of a few KiB are not.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def tracks_key(vehicle: str) -> str:
    return f"companion/{vehicle}/camera/tracks"


def image_key(vehicle: str) -> str:
    return f"sitl/{vehicle}/camera/image"


def estimate_key(vehicle: str) -> str:
    return f"companion/{vehicle}/nav/estimate"


def health_key(vehicle: str) -> str:
    return f"companion/{vehicle}/health"


@dataclass
class ZenohConfig:
    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    connect_timeout_ms: int = -1  # -1: keep trying in the background (peer, router); a client's open blocks so long
    shared_memory: bool = False  # Zenoh's shared-memory transport (see the module docstring); Zenoh's default is on


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open a session; raises ``ValueError`` with one clear line when Zenoh refuses the configuration."""
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(cfg.mode))
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
        # Keep trying to reach the endpoints we were given: the peer may start later or restart.
        conf.insert_json5("connect/timeout_ms", json.dumps(cfg.connect_timeout_ms))
        conf.insert_json5("connect/exit_on_failure", "false")
        return zenoh.open(conf)
    except Exception as e:  # zenoh raises ZError, also for a malformed endpoint in insert_json5
        msg = str(e).split(" at /")[0]
        raise ValueError(
            f"cannot open Zenoh session ({cfg.mode}, listen {cfg.listen}, connect {cfg.connect}): {msg}"
        ) from None
