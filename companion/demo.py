"""`make demo`: the mock autopilot and the service together on loopback, scored live against truth.

Starts ``companion run`` and ``companion-sitl`` as separate processes (UDP on 127.0.0.1), flies the paper
scenario at the given speed-up, stops both, and prints the score. Nothing else is needed: no hardware, no router.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="companion-demo", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("out/demo/live"))
    p.add_argument("--speedup", type=float, default=5.0)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--scenario", default="paper")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    port = _free_udp_port()
    score, health = args.out / "score.json", args.out / "health.json"
    comp_log = (args.out / "companion.log").open("w")
    comp = subprocess.Popen(
        [
            str(BIN / "companion"),
            "run",
            "--link",
            f"udpin:127.0.0.1:{port}",
            "--health-file",
            str(health),
            "--record-dir",
            str(args.out / "recordings"),
        ],
        stdout=comp_log,
        stderr=subprocess.STDOUT,
    )
    try:
        time.sleep(1.0)
        print(f"companion run listening on udpin:127.0.0.1:{port} (log: {args.out / 'companion.log'})")
        rc = subprocess.call(
            [
                str(BIN / "companion-sitl"),
                "--scenario",
                args.scenario,
                "--link",
                f"udpout:127.0.0.1:{port}",
                "--speedup",
                str(args.speedup),
                "--duration",
                str(args.duration),
                "--score",
                str(score),
            ]
        )
    finally:
        comp.send_signal(signal.SIGTERM)
        try:
            comp.wait(timeout=10)
        except subprocess.TimeoutExpired:
            comp.kill()
        comp_log.close()
    if rc != 0:
        print(f"companion-sitl exited with {rc}; see {args.out}", file=sys.stderr)
        return rc
    s = json.loads(score.read_text())
    a = s["attitude"]
    print(
        f"\nlive run scored by the simulator (t ≥ {s.get('score_after_s', 20)} s): roll {a['roll_rms_deg']:.2f}° "
        f"pitch {a['pitch_rms_deg']:.2f}° yaw {a['yaw_rms_deg']:.2f}° RMS, velocity {s['velocity_rms_mps']:.3f} m/s, "
        f"position {s['position_rms_m']:.2f} m; ATTITUDE {s['rates_hz'].get('ATTITUDE', 0):.0f} Hz, "
        f"VISION_POSITION_ESTIMATE {s['rates_hz'].get('VISION_POSITION_ESTIMATE', 0):.0f} Hz, "
        f"latency median {s['latency_ms']['median']:.1f} ms"
    )
    print(f"score: {score}   service health: {health}")
    print("(vision is not yet in the live loop — the camera worker is issue 4 — so yaw is GPS/INS-only here)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
