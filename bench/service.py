"""Service benchmarks: ingest + filter throughput in process, and RAW_IMU → ATTITUDE latency over UDP.

    python bench/service.py [--latency-seconds 20]

Throughput: the paper scenario's RAW_IMU/GPS_RAW_INT frames are encoded once, then parsed by pymavlink and
handled by the service (ingest adapter, navigator, output encoding); the navigator alone on the same samples
is the baseline measured in the same run. Latency: companion-sitl and companion run as processes on loopback
at real time, 100 Hz and 400 Hz IMU; the simulator measures from sending each RAW_IMU to receiving the
ATTITUDE stamped with its time.
"""

from __future__ import annotations

import argparse
import json
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def throughput() -> None:
    from companion.adapters.mavlink_io import mavlink
    from companion.config import load_config
    from companion.nav.navigator import Navigator
    from companion.service import CompanionService
    from sitl.mavlink_io import gps_raw_int, imu_message
    from sitl.scenarios import make_scenario, simulate

    class Sink:
        def write(self, b: bytes) -> None:
            pass

    class Conn:
        mav = mavlink.MAVLink(Sink(), srcSystem=1, srcComponent=197)

    sim = simulate(make_scenario("paper"), 0, camera=False)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3).pack(enc),
    ]
    ev = sim.events()
    for _, kind, x in ev:
        t_us = round(x.time_s * 1e6)
        m = (
            imu_message(enc, "raw", t_us, x.dvel_b_mps / x.dt_s, x.dtheta_b_rad / x.dt_s)
            if kind == 0
            else gps_raw_int(enc, t_us, x)
        )
        frames.append(m.pack(enc))
    blob = b"".join(frames)
    n = len(sim.imu)

    def service_path() -> float:
        cfg = load_config(None)
        svc = CompanionService(cfg, Conn())
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        t0 = time.perf_counter()
        for msg in parser.parse_buffer(blob) or []:
            svc.handle(msg)
        return time.perf_counter() - t0

    def nav_only() -> float:
        nav = Navigator(load_config(None).filter)
        t0 = time.perf_counter()
        for _, kind, x in ev:
            nav.imu(x) if kind == 0 else nav.gps(x)
        return time.perf_counter() - t0

    ts = min(service_path() for _ in range(3))
    tn = min(nav_only() for _ in range(3))
    print(f"machine: {platform.machine()} python {platform.python_version()}")
    print(f"ingest + filter (parse, adapter, navigator, outputs): {n / ts:9.0f} IMU samples/s")
    print(f"navigator alone on the same samples (baseline):     {n / tn:9.0f} IMU samples/s  (ratio {tn / ts:.2f})")


def latency(rate_hz: float, seconds: float) -> dict:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory() as d:
        cfgf = Path(d) / "c.toml"
        cfgf.write_text(f"[imu]\nrate_hz = {rate_hz}\n")
        comp = subprocess.Popen(
            [
                str(BIN / "companion"),
                "run",
                "--config",
                str(cfgf),
                "--link",
                f"udpin:127.0.0.1:{port}",
                "--no-zenoh",
                "--no-record",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            time.sleep(1.0)
            score = Path(d) / "s.json"
            subprocess.run(
                [
                    str(BIN / "companion-sitl"),
                    "--link",
                    f"udpout:127.0.0.1:{port}",
                    "--imu-rate",
                    str(rate_hz),
                    "--duration",
                    str(seconds),
                    "--score",
                    str(score),
                    "--score-after",
                    "5",
                ],
                stdout=subprocess.DEVNULL,
                check=True,
            )
            s = json.loads(score.read_text())
        finally:
            comp.send_signal(signal.SIGTERM)
            comp.wait(timeout=10)
    return s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--latency-seconds", type=float, default=20.0)
    a = ap.parse_args()
    throughput()
    for rate in (100.0, 400.0):
        s = latency(rate, a.latency_seconds)
        lat = s["latency_ms"]
        print(
            f"RAW_IMU → ATTITUDE latency at {rate:.0f} Hz IMU (real time, loopback UDP): "
            f"median {lat['median']:.2f} ms, "
            f"p99 {lat['p99']:.2f} ms; RAW_IMU received {s['imu']['rate_hz']:.0f} Hz, "
            f"ATTITUDE {s['rates_hz'].get('ATTITUDE', 0):.0f} Hz"
        )


if __name__ == "__main__":
    main()
