"""`make demo`: the mock autopilot, the camera worker and the service together on loopback, scored live.

Starts ``companion run`` (MAVLink on UDP 127.0.0.1, Zenoh listening on a free port), ``companion camera
--source sim`` (OpenCV tracking of the simulator's rendered frames) and ``companion-sitl --camera frames`` as
separate processes, flies the paper scenario, stops everything in order and prints the simulator's score.
Nothing else is needed: no hardware, no router.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
from pathlib import Path

from sitl.procs import SERVICE_READY_LINE, free_port, wait_for_line

BIN = Path(sys.executable).parent


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="companion-demo", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("out/demo/live"))
    p.add_argument("--speedup", type=float, default=2.0)
    p.add_argument("--camera", choices=["frames", "tracks", "off"], default="frames")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--scenario", default="paper")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    port, zport, sport = free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    gport, fport = free_port(), free_port(socket.SOCK_STREAM)
    score, health = args.out / "score.json", args.out / "health.json"
    logs = {name: (args.out / f"{name}.log").open("w") for name in ("companion", "camera")}
    comp = subprocess.Popen(
        [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{port}", "--health-file", str(health),
         "--record-dir", str(args.out / "recordings"), "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
         "--gcs", f"udpout:127.0.0.1:{gport}", "--foxglove", str(fport),
         "--imu-profile", "paper-raw-imu"],  # every scenario flies the paper's IMU through RAW_IMU
        stdout=logs["companion"], stderr=subprocess.STDOUT,
    )  # fmt: skip
    cam = None
    try:
        wait_for_line(args.out / "companion.log", SERVICE_READY_LINE, comp)  # listening before the flight starts
        print(
            f"companion run: MAVLink udpin:127.0.0.1:{port}, Zenoh tcp/127.0.0.1:{zport} (log {args.out}/companion.log)"
        )
        print(
            "watch it live while it flies:\n"
            f"  ground station: MAVLink on udp 127.0.0.1:{gport} (`mavproxy.py --master=udpin:127.0.0.1:{gport}`, "
            "or a UDP link on that port in QGroundControl / Mission Planner)\n"
            f"  Foxglove: open a connection to ws://127.0.0.1:{fport}\n"
            f"  fleet table: `companion fleet --connect tcp/127.0.0.1:{zport}` (one is printed half-way)"
        )
        if args.camera == "frames":
            cam = subprocess.Popen(
                [str(BIN / "companion"), "camera", "--source", "sim", "--connect", f"tcp/127.0.0.1:{zport}",
                 "--connect", f"tcp/127.0.0.1:{sport}"],
                stdout=logs["camera"], stderr=subprocess.STDOUT,
            )  # fmt: skip
            print(f"companion camera: tracking the simulator's frames (log {args.out}/camera.log)")
        sitl = subprocess.Popen(
            [
                str(BIN / "companion-sitl"), "--scenario", args.scenario, "--link", f"udpout:127.0.0.1:{port}",
                "--speedup", str(args.speedup), "--duration", str(args.duration), "--score", str(score),
                "--camera", args.camera, "--zenoh-connect", f"tcp/127.0.0.1:{zport}",
                "--zenoh-listen", f"tcp/127.0.0.1:{sport}",
            ]
        )  # fmt: skip
        try:
            sitl.wait(timeout=0.5 * args.duration / max(args.speedup, 1e-3))
        except subprocess.TimeoutExpired:  # half-way: what an operator watching the fleet sees
            table = subprocess.run(
                [str(BIN / "companion"), "fleet", "--connect", f"tcp/127.0.0.1:{zport}", "--once"],
                capture_output=True, text=True, timeout=30,
            )  # fmt: skip
            print("\n`companion fleet --once` half-way through the flight:\n" + table.stdout)
        rc = sitl.wait()
    finally:
        if cam is not None:
            _stop(cam)
        _stop(comp)
        for f in logs.values():
            f.close()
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
    h = json.loads(health.read_text())
    print(f"vision fused {h['navigator'].get('vision.fused', 0)} times; score {score}; service health {health}")
    print(f"recording: {args.out / 'recordings'} (open in Foxglove, or `companion replay` it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
