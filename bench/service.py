"""Service benchmarks: ingest + filter throughput in process, RAW_IMU → ATTITUDE latency over UDP, and the CPU and
memory of a live `companion run`.

    python bench/service.py [--latency-seconds 20] [--repeat 3] [--resources-seconds 0]

Throughput: the paper scenario's RAW_IMU/GPS_RAW_INT frames are encoded once, then parsed by pymavlink and
handled by the service (ingest adapter, navigator, output encoding); the navigator alone on the same samples
is the baseline measured in the same run, pymavlink's parsing alone shows where the rest goes. Latency:
companion-sitl and companion run as processes on loopback at real time, 100 Hz and 400 Hz IMU; the simulator
measures from sending each RAW_IMU to receiving the ATTITUDE stamped with its time. Resources
(``--resources-seconds S`` > 0): ``companion run`` (Zenoh on, recording on) against ``companion-sitl --camera
tracks`` at 100 Hz IMU and 20 Hz feature tracks, real time; the service's /proc/<pid>/stat CPU time and VmRSS are
sampled every second over S seconds after a warm-up. :func:`throughput`, :func:`latency` and :func:`resources`
return dicts (``bench/suite.py``).
"""

from __future__ import annotations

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
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `companion` sets it (companion/cli.py), before numpy loads

from benchlib import (
    bench_parser,
    console,
    free_port,
    machine_line,
    proc_cpu_s,
    proc_rss_mb,
    process,
    rates,
    timed,
    wait_started,
)


def throughput(repeat: int = 3, duration_s: float = 60.0) -> dict:
    """IMU samples/s through pymavlink parsing + the service's handling, the navigator alone and parsing alone."""
    from companion.adapters.mavlink_io import mavlink
    from companion.nav.navigator import Navigator
    from companion.onboard.config import load_config
    from companion.onboard.service import CompanionService
    from sitl.mavlink_io import gps_raw_int, imu_message
    from sitl.scenarios import make_scenario, simulate

    class Sink:
        def write(self, b: bytes) -> None:
            pass

    class Conn:
        mav = mavlink.MAVLink(Sink(), srcSystem=1, srcComponent=197)

    sim = simulate(make_scenario("paper", duration_s=duration_s), 0, camera=False)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3).pack(enc),
    ]
    ev = list(sim.events())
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
    cfg = load_config(None)

    def service_path() -> None:
        svc = CompanionService(cfg, Conn())
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        for msg in parser.parse_buffer(blob) or []:
            svc.handle(msg)

    def parse_only() -> None:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        parser.parse_buffer(blob)

    def nav_only() -> None:
        nav = Navigator(cfg.filter)
        for _, kind, x in ev:
            nav.imu(x) if kind == 0 else nav.gps(x)

    return {
        "samples": n,
        "gps_fixes": len(ev) - n,
        "repeat": repeat,
        "service": rates(n, timed(service_path, repeat)),
        "navigator": rates(n, timed(nav_only, repeat)),
        "parse_only": rates(n, timed(parse_only, repeat)),
    }


def _companion_cmd(cfgf: Path, port: int, *extra: str) -> list[str]:
    return [console("companion"), "run", "--config", str(cfgf), "--link", f"udpin:127.0.0.1:{port}", *extra]


def _sitl_cmd(port: int, rate_hz: float, seconds: float, score: Path, score_after: float, *extra: str) -> list[str]:
    return [console("companion-sitl"), "--link", f"udpout:127.0.0.1:{port}", "--imu-rate", str(rate_hz),
            "--duration", str(seconds), "--score", str(score), "--score-after", str(score_after), *extra]  # fmt: skip


def latency(rate_hz: float, seconds: float, score_after: float = 5.0) -> dict:
    """companion-sitl's score of a real-time run against ``companion run`` (no Zenoh, no recording) on loopback
    UDP; its ``latency_ms`` is RAW_IMU sent → ATTITUDE of that time received."""
    port = free_port()
    with tempfile.TemporaryDirectory() as d:
        cfgf = Path(d) / "c.toml"
        cfgf.write_text(f"[imu]\nrate_hz = {rate_hz}\n")
        log = Path(d) / "companion.log"
        with process(_companion_cmd(cfgf, port, "--no-zenoh", "--no-record"), log, cwd=d) as comp:
            wait_started(comp, log)
            score = Path(d) / "s.json"
            subprocess.run(_sitl_cmd(port, rate_hz, seconds, score, score_after), stdout=subprocess.DEVNULL,
                           check=True, timeout=seconds + 60, cwd=d)  # fmt: skip
            return json.loads(score.read_text())


def resources(
    seconds: float = 60.0, warmup_s: float = 10.0, imu_rate_hz: float = 100.0, camera_rate_hz: float = 20.0
) -> dict:
    """CPU % (of one core) and VmRSS of ``companion run`` at ``imu_rate_hz`` IMU and ``camera_rate_hz`` feature
    tracks from ``companion-sitl --camera tracks``, real time on loopback, sampled every second over ``seconds``
    after ``warmup_s``. The service runs as deployed: Zenoh on, recording to MCAP on (in a temporary directory)."""
    mport, zport, sport = free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    flight_s = warmup_s + seconds + 2.0
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cfgf = tmp / "c.toml"
        cfgf.write_text(f"[imu]\nrate_hz = {imu_rate_hz}\n")
        health = tmp / "health.json"
        score = tmp / "score.json"
        comp_cmd = _companion_cmd(cfgf, mport, "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--record-dir",
                                  str(tmp / "rec"), "--health-file", str(health))  # fmt: skip
        sitl_cmd = _sitl_cmd(mport, imu_rate_hz, flight_s, score, warmup_s, "--camera", "tracks", "--camera-rate",
                             str(camera_rate_hz), "--zenoh-connect", f"tcp/127.0.0.1:{zport}", "--zenoh-listen",
                             f"tcp/127.0.0.1:{sport}")  # fmt: skip
        with process(comp_cmd, tmp / "companion.log", cwd=tmp) as comp:  # its state directory: tmp
            started = wait_started(comp, tmp / "companion.log")
            time.sleep(0.5)
            rss_idle = proc_rss_mb(comp.pid) if started else None  # running, no traffic yet
            with process(sitl_cmd, tmp / "sitl.log", cwd=tmp) as sitl:
                t_start = time.monotonic()
                time.sleep(warmup_s)
                samples = []  # (wall, service cpu, service rss, sitl cpu)
                t_next = time.monotonic()
                while time.monotonic() - t_start < warmup_s + seconds + 0.5:
                    if comp.poll() is not None or sitl.poll() is not None:
                        raise RuntimeError(
                            f"a process ended early (companion {comp.returncode}, sitl {sitl.returncode}): "
                            + (tmp / "companion.log").read_text()[-500:]
                            + (tmp / "sitl.log").read_text()[-500:]
                        )
                    samples.append((time.monotonic(), proc_cpu_s(comp.pid), proc_rss_mb(comp.pid),
                                    proc_cpu_s(sitl.pid)))  # fmt: skip
                    t_next += 1.0
                    time.sleep(max(0.0, t_next - time.monotonic()))
                with contextlib.suppress(subprocess.TimeoutExpired):
                    sitl.wait(timeout=flight_s + 30.0 - (time.monotonic() - t_start))
            time.sleep(0.5)
        # the service has been stopped (SIGTERM) here and has written its health file
        s = json.loads(score.read_text()) if score.exists() else {}
        h = json.loads(health.read_text()) if health.exists() else {}
    if len(samples) < 2:
        raise RuntimeError("too few samples")
    (w0, c0, r0, s0), (w1, c1, r1, s1) = samples[0], samples[-1]
    rss = [x[2] for x in samples]
    nav, svc = h.get("navigator", {}), h.get("service", {})
    return {
        "window_s": w1 - w0,
        "warmup_s": warmup_s,
        "imu_rate_hz": imu_rate_hz,
        "camera_rate_hz": camera_rate_hz,
        "cpu_percent": 100.0 * (c1 - c0) / (w1 - w0),
        "sitl_cpu_percent": 100.0 * (s1 - s0) / (w1 - w0),
        "rss_mb_mean": sum(rss) / len(rss),
        "rss_mb_first": r0,
        "rss_mb_last": r1,
        "rss_mb_max": max(rss),
        "rss_growth_mb": r1 - r0,
        "rss_mb_idle": rss_idle,
        "samples": len(samples),
        "vision_fused": nav.get("vision.fused"),
        "tracks_received": svc.get("tracks.received"),
        "imu_rate_hz_seen": h.get("imu_rate_hz"),
        "attitude_rate_hz": (s.get("rates_hz") or {}).get("ATTITUDE"),
        "yaw_rms_deg": (s.get("attitude") or {}).get("yaw_rms_deg"),
    }


def main() -> None:
    ap = bench_parser(__doc__, repeat_help="throughput: best of this many")
    ap.add_argument("--latency-seconds", type=float, default=20.0)
    ap.add_argument("--resources-seconds", type=float, default=0.0, help="> 0: CPU/RSS of companion run this long")
    a = ap.parse_args()
    r = throughput(a.repeat)
    sv, nv, po = r["service"], r["navigator"], r["parse_only"]
    print(machine_line())
    print(f"IMU samples/s, best of {a.repeat}                             wall clock   per CPU second")
    print(f"ingest + filter (parse, adapter, navigator, outputs): {sv['per_s']:9.0f}   {sv['per_cpu_s']:9.0f}")
    print(f"navigator alone on the same samples (baseline):       {nv['per_s']:9.0f}   {nv['per_cpu_s']:9.0f}"
          f"   (ratio {sv['per_s'] / nv['per_s']:.2f})")  # fmt: skip
    print(f"pymavlink parse_buffer alone:                         {po['per_s']:9.0f}   {po['per_cpu_s']:9.0f}")
    for rate in (100.0, 400.0):
        s = latency(rate, a.latency_seconds)
        lat = s["latency_ms"]
        print(
            f"RAW_IMU → ATTITUDE latency at {rate:.0f} Hz IMU (real time, loopback UDP): "
            f"median {lat['median']:.2f} ms, "
            f"p99 {lat['p99']:.2f} ms; RAW_IMU received {s['imu']['rate_hz']:.0f} Hz, "
            f"ATTITUDE {s['rates_hz'].get('ATTITUDE') or 0:.0f} Hz"
        )
    if a.resources_seconds > 0:
        x = resources(a.resources_seconds)
        print(
            f"companion run at {x['imu_rate_hz']:.0f} Hz IMU + {x['camera_rate_hz']:.0f} Hz tracks, real time, over "
            f"{x['window_s']:.0f} s: CPU {x['cpu_percent']:.1f} % of one core, RSS {x['rss_mb_mean']:.1f} MB "
            f"(growth {x['rss_growth_mb']:+.2f} MB); companion-sitl CPU {x['sitl_cpu_percent']:.1f} %"
        )


if __name__ == "__main__":
    main()
