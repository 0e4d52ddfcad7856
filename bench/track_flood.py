"""A local Zenoh peer floods the tracks key with oversized messages; what the autopilot sees meanwhile.

    python bench/track_flood.py [--tracks 100000] [--hz 4] [--seconds 30] [--warmup 10]

``companion run`` (Zenoh on, recording on unless ``--no-record``, as deployed) against ``companion-sitl --camera
tracks`` at real time on loopback; after ``--warmup`` s a third process (this one) publishes messages of
``--tracks`` tracks at ``--hz`` on ``companion/uav1/camera/tracks``, each stamped with the time of the simulator's
latest track message (so it is not dropped as stale). Reported: the simulator's RAW_IMU → ATTITUDE latency
(median, p99) and longest HEARTBEAT silence over the flood window, the service's own latency p99 (health file)
and its track counters.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from benchlib import console, free_port, process, wait_started


def flood(
    tracks: int = 100_000, hz: float = 4.0, seconds: float = 30.0, warmup_s: float = 10.0, record: bool = True
) -> dict:
    import numpy as np

    from companion.adapters.tracks_codec import decode_tracks
    from companion.adapters.zenoh_io import ZenohConfig, open_session, tracks_key
    from companion.proto import tracks_pb2

    mport, zport, sport = free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    flight_s = warmup_s + seconds + 2.0
    rng = np.random.default_rng(0)
    m = tracks_pb2.FeatureTracks(version=1, sigma_px=1.0, fx_px=500.0, fy_px=500.0, source="flood")
    m.track_id.extend(range(1, tracks + 1))
    m.u.extend(rng.uniform(-0.5, 0.5, tracks).tolist())
    m.v.extend(rng.uniform(-0.4, 0.4, tracks).tolist())
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cfgf = tmp / "c.toml"
        cfgf.write_text("")
        health, score = tmp / "health.json", tmp / "score.json"
        rec = ["--record-dir", str(tmp / "rec")] if record else ["--no-record"]
        comp_cmd = [console("companion"), "run", "--config", str(cfgf), "--link", f"udpin:127.0.0.1:{mport}",
                    "--zenoh-listen", f"tcp/127.0.0.1:{zport}", *rec, "--health-file", str(health)]  # fmt: skip
        sitl_cmd = [console("companion-sitl"), "--link", f"udpout:127.0.0.1:{mport}", "--duration",
                    str(flight_s), "--score", str(score), "--score-after", str(warmup_s), "--camera", "tracks",
                    "--zenoh-connect", f"tcp/127.0.0.1:{zport}", "--zenoh-listen",
                    f"tcp/127.0.0.1:{sport}"]  # fmt: skip
        with process(comp_cmd, tmp / "companion.log", cwd=tmp) as comp:
            wait_started(comp, tmp / "companion.log")
            session = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{zport}"]))
            latest = {"t": 0}

            def seen(sample) -> None:
                with contextlib.suppress(Exception):
                    latest["t"] = round(decode_tracks(sample.payload.to_bytes()).time_s * 1e6)

            sub = session.declare_subscriber(tracks_key("uav1"), seen)
            pub = session.declare_publisher(tracks_key("uav1"))
            sent = 0
            try:
                with process(sitl_cmd, tmp / "sitl.log", cwd=tmp) as sitl:
                    t0 = time.monotonic()
                    time.sleep(warmup_s)
                    t_next = time.monotonic()
                    while time.monotonic() - t0 < warmup_s + seconds:
                        m.time_usec, m.seq = latest["t"], sent
                        pub.put(m.SerializeToString())
                        sent += 1
                        t_next += 1.0 / hz
                        time.sleep(max(0.0, t_next - time.monotonic()))
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        sitl.wait(timeout=flight_s + 60.0 - (time.monotonic() - t0))
            finally:
                sub.undeclare()
                pub.undeclare()
                session.close()
            time.sleep(0.5)
        s = json.loads(score.read_text()) if score.exists() else {}
        h = json.loads(health.read_text()) if health.exists() else {}
    svc = h.get("service", {})
    return {
        "tracks_per_message": tracks,
        "message_bytes": len(m.SerializeToString()),
        "hz": hz,
        "recording": record,
        "flood_s": seconds,
        "sent": sent,
        "autopilot_latency_ms": s.get("latency_ms"),
        "heartbeat_max_gap_s": s.get("heartbeat_max_gap_s"),
        "attitude_rate_hz": (s.get("rates_hz") or {}).get("ATTITUDE"),
        "service_latency_ms": h.get("latency_ms"),
        "tracks": {k: v for k, v in svc.items() if k.startswith("tracks.")},
        "vision_fused": h.get("navigator", {}).get("vision.fused"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=100_000)
    ap.add_argument("--hz", type=float, default=4.0)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--warmup", type=float, default=10.0)
    ap.add_argument("--no-record", action="store_true", help="the service without its MCAP recording")
    a = ap.parse_args()
    print(json.dumps(flood(a.tracks, a.hz, a.seconds, a.warmup, not a.no_record), indent=1))


if __name__ == "__main__":
    main()
