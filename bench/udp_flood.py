"""Many UDP senders against the service's listening sockets: what they cost the flight, and who hears us.

    python bench/udp_flood.py link --senders 1000 [--at 15] [--duration 55]
    python bench/udp_flood.py gcs [--flood-s 10]

``link``: companion-sitl (``udpout``) → ``companion run`` (``udpin``); ``--at`` seconds into the flight, SENDERS
local sockets each send the autopilot link one byte and stay open. Prints the simulator's score (RAW_IMU →
ATTITUDE/VISION_POSITION_ESTIMATE latency at the autopilot, HEARTBEATs of ours it received), the service's own
health latency, what the strangers received, and how long the service took to stop on SIGINT.

``gcs``: a signed ground station on a ``udpin`` ground-station endpoint (signing on), then one-byte unsigned
datagrams from fresh ports for ``--flood-s`` seconds: datagrams the ground station receives in the 10 s before and
during the flood.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.procs import free_port, process

BIN = Path(sys.executable).parent


def _sitl(*args: str) -> list[str]:
    exe = BIN / "companion-sitl"
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "sitl.cli", *args]


def _stop_time(p, sig=signal.SIGINT, limit_s: float = 60.0) -> float:
    """Seconds from ``sig`` until the process exits (``limit_s`` when it did not)."""
    t0 = time.monotonic()
    p.send_signal(sig)
    try:
        p.wait(timeout=limit_s)
    except Exception:
        return limit_s
    return time.monotonic() - t0


def link(senders: int, at_s: float, duration_s: float, out: Path) -> dict:
    port = free_port()
    health, score = out / "health.json", out / "score.json"
    comp = [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{port}", "--no-zenoh", "--no-record",
            "--health-file", str(health)]  # fmt: skip
    sim = _sitl("--scenario", "paper", "--link", f"udpout:127.0.0.1:{port}", "--speedup", "1", "--duration",
                str(duration_s), "--score", str(score), "--seed", "3")  # fmt: skip
    socks: list[socket.socket] = []
    stop_s = None
    with process(comp, out / "companion.log") as cp:
        time.sleep(1.0)
        with process(sim, out / "sitl.log") as sp:
            t0 = time.monotonic()
            while time.monotonic() - t0 < at_s and sp.poll() is None:
                time.sleep(0.1)
            for _ in range(senders):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setblocking(False)
                s.sendto(b"\x00", ("127.0.0.1", port))
                socks.append(s)
            sp.wait(timeout=duration_s * 20 + 60)
        stop_s = _stop_time(cp)
    heard = 0
    for s in socks:
        try:
            s.recv(65535, socket.MSG_PEEK)  # non-blocking socket: raises when nothing came
            heard += 1
        except BlockingIOError:
            pass
        s.close()
    sc = json.loads(score.read_text())
    h = json.loads(health.read_text()) if health.exists() else {}
    return {
        "senders": senders,
        "latency_at_autopilot_ms": sc["latency_ms"],
        "heartbeats_received": sc["received"].get("HEARTBEAT", 0),
        "attitude_received": sc["received"].get("ATTITUDE", 0),
        "flight_s": sc["duration_s"],
        "wall_s": sc["wall_s"],
        "health_latency_ms": h.get("latency_ms"),
        "health_processing_ms": h.get("processing_ms"),
        "health_link": h.get("link"),
        "strangers_that_heard_us": heard,
        "sigint_to_exit_s": stop_s,
    }


def gcs(flood_s: float, out: Path) -> dict:
    from companion.adapters.mavlink_io import mavlink, mavutil

    port, gport = free_port(), free_port()
    key = bytes(range(1, 33))
    (out / "key").write_text(key.hex())
    os.chmod(out / "key", 0o600)
    cfg = out / "companion.toml"
    cfg.write_text(f'state_directory = "{out / "state"}"\n[gcs]\nenabled = true\nurl = "udpin:127.0.0.1:{gport}"\n'
                   f'[signing]\nenabled = true\nkey_file = "{out / "key"}"\n')  # fmt: skip
    comp = [str(BIN / "companion"), "run", "--config", str(cfg), "--link", f"udpin:127.0.0.1:{port}", "--no-zenoh",
            "--no-record", "--health-file", str(out / "health.json")]  # fmt: skip
    sim = _sitl("--scenario", "paper", "--link", f"udpout:127.0.0.1:{port}", "--speedup", "1", "--duration",
                str(30 + flood_s + 20), "--seed", "3")  # fmt: skip
    g = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gport}", source_system=255, source_component=190)
    g.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None, link_id=1)

    def listen(seconds: float, flood: bool) -> int:
        n, end, beat = 0, time.monotonic() + seconds, 0.0
        while time.monotonic() < end:
            if time.monotonic() >= beat:
                beat = time.monotonic() + 1.0
                g.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if flood:
                for _ in range(20):
                    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                        s.sendto(b"\x00", ("127.0.0.1", gport))
            r, _, _ = select.select([g.port], [], [], 0.001 if flood else 0.02)
            while r:
                try:
                    g.port.recvfrom(65536)
                    n += 1
                except BlockingIOError:
                    break
        return n

    with process(comp, out / "companion.log"), process(sim, out / "sitl.log"):
        listen(15.0, False)  # the service starts, hears the autopilot and the ground station
        before = listen(10.0, False)
        during = listen(flood_s, True)
    g.close()
    h = json.loads((out / "health.json").read_text())["service"]
    return {"received_10s_before": before, "received_during_flood": during, "flood_s": flood_s,
            "counters": {k: v for k, v in h.items() if k.startswith("gcs.")}}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("link", "gcs"))
    ap.add_argument("--senders", type=int, default=1000)
    ap.add_argument("--at", type=float, default=15.0, help="link: seconds into the flight")
    ap.add_argument("--duration", type=float, default=55.0, help="link: seconds of flight")
    ap.add_argument("--flood-s", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="udp-flood-"))
    out.mkdir(parents=True, exist_ok=True)
    r = link(a.senders, a.at, a.duration, out) if a.mode == "link" else gcs(a.flood_s, out)
    print(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
