"""Frame time → fusion latency in the service, live: companion-sitl → (companion camera) → companion run on loopback.

    python bench/vision_latency.py [--seconds 60] [--speedup 1] [--loop frames|tracks]...

Two loops, each as separate processes (the service as deployed: Zenoh on, recording on, in a temporary directory):
  frames  companion-sitl --camera frames (rendered 640×480 images on Zenoh) → companion camera --source sim (the
          real OpenCV tracker, its default configuration) → companion run;
  tracks  companion-sitl --camera tracks (ideal tracks on Zenoh) → companion run.
The figure is the service's own (``vision_latency_ms`` in its health file): for every vision update it fuses, the
host time from the arrival of the RAW_IMU stamped at the frame's time to the end of the fusion. The simulator
publishes a frame right after the IMU epoch of its time (rendered ahead), so in the frames loop this is the image's
transfer, the tracker, the tracks' transfer and the service's queueing and update; in the tracks loop the transfer
and the update alone. The service keeps the last 500 values. Prints figures; never asserts.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import socket
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchlib import console, free_port, process, wait_started

LOOPS = ("frames", "tracks")
_CAM_STOP = re.compile(r"stopping: camera: frames in (\d+) out (\d+).*? (\d+) tracks/frame.*?tracking ([0-9.]+) ms")


def run_loop(loop: str, seconds: float = 60.0, speedup: float = 1.0, seed: int = 0) -> dict:
    """One flight of the paper scenario through ``loop`` ("frames" or "tracks"); the service's vision latency and
    counters, the simulator's score and, for "frames", the camera worker's own figures."""
    if loop not in LOOPS:
        raise ValueError(f"loop must be one of {LOOPS}, got {loop!r}")
    mport, zport, sport = free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        health, score = tmp / "health.json", tmp / "score.json"
        comp = [console("companion"), "run", "--link", f"udpin:127.0.0.1:{mport}", "--zenoh-listen",
                f"tcp/127.0.0.1:{zport}", "--record-dir", str(tmp / "rec"), "--health-file", str(health)]  # fmt: skip
        sim = [console("companion-sitl"), "--scenario", "paper", "--link", f"udpout:127.0.0.1:{mport}", "--speedup",
               str(speedup), "--duration", str(seconds), "--seed", str(seed), "--camera", loop, "--zenoh-connect",
               f"tcp/127.0.0.1:{zport}", "--zenoh-listen", f"tcp/127.0.0.1:{sport}", "--score", str(score),
               "--score-after", str(min(20.0, seconds / 2))]  # fmt: skip
        cam = [console("companion"), "camera", "--source", "sim", "--connect", f"tcp/127.0.0.1:{zport}",
               "--connect", f"tcp/127.0.0.1:{sport}"]  # fmt: skip
        cam_log = tmp / "camera.log"
        with process(comp, tmp / "companion.log", cwd=tmp) as c:  # its state directory: tmp
            wait_started(c, tmp / "companion.log")
            worker = process(cam, cam_log, cwd=tmp) if loop == "frames" else contextlib.nullcontext()
            with worker:
                if loop == "frames":
                    time.sleep(1.0)  # the worker's imports (OpenCV, Zenoh); it then reconnects by itself
                with process(sim, tmp / "sitl.log", cwd=tmp) as s:
                    s.wait(timeout=seconds / speedup + 120.0)
            time.sleep(0.5)
        # the service has been stopped (SIGTERM) here and has written its health file
        if s.returncode != 0 or not health.exists():
            logs = (tmp / "sitl.log").read_text()[-800:] + (tmp / "companion.log").read_text()[-800:]
            raise RuntimeError(f"{loop}: companion-sitl exited {s.returncode}: {logs}")
        h = json.loads(health.read_text())
        sc = json.loads(score.read_text()) if score.exists() else {}
        m = _CAM_STOP.search(cam_log.read_text(errors="replace")) if loop == "frames" else None
    lat = h.get("vision_latency_ms") or {}
    out = {
        "loop": loop,
        "seconds": seconds,
        "speedup": speedup,
        "latency_ms": {"median": lat.get("median"), "p99": lat.get("p99"), "n": h["queues"]["vision_latency_ms"]},
        "vision_fused": h["navigator"].get("vision.fused", 0),
        "tracks_received": h["service"].get("tracks.received", 0),
        "yaw_rms_deg": (sc.get("attitude") or {}).get("yaw_rms_deg"),
        "score_after_s": sc.get("score_after_s"),
    }
    if m:
        out["camera"] = {"frames_in": int(m[1]), "frames_out": int(m[2]), "tracks_per_frame": int(m[3]),
                         "tracking_ms_median": float(m[4])}  # fmt: skip
    return out


def bench(seconds: float = 60.0, speedup: float = 1.0, loops: tuple[str, ...] = LOOPS) -> dict:
    """:func:`run_loop` for each of ``loops``, keyed by loop."""
    return {loop: run_loop(loop, seconds, speedup) for loop in loops}


def describe(r: dict) -> str:
    lat = r["latency_ms"]
    fig = "no vision update fused" if lat["median"] is None else (
        f"median {lat['median']:.1f} ms, p99 {lat['p99']:.1f} ms over {lat['n']} fused updates")  # fmt: skip
    extra = ""
    if "camera" in r:
        c = r["camera"]
        extra = (f"; worker: {c['frames_out']}/{c['frames_in']} frames, {c['tracks_per_frame']} tracks/frame, "
                 f"tracking {c['tracking_ms_median']:.1f} ms/frame (median)")  # fmt: skip
    yaw = "—" if r["yaw_rms_deg"] is None else f"{r['yaw_rms_deg']:.2f}°"
    return (f"  {r['loop']:6s} frame time → fused: {fig}; {r['vision_fused']} fused, {r['tracks_received']} track "
            f"messages, yaw RMS {yaw} (t ≥ {r['score_after_s']} s){extra}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds of the paper flight per loop")
    ap.add_argument("--speedup", type=float, default=1.0, help="simulator speed-up (frames: at most about 4)")
    ap.add_argument("--loop", action="append", choices=LOOPS, help="only this loop (repeatable; default both)")
    a = ap.parse_args()
    loops = tuple(a.loop or LOOPS)
    print(f"vision latency bench: paper scenario {a.seconds:g} s at {a.speedup:g}×; {platform.machine()}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    for loop in loops:
        print(describe(run_loop(loop, a.seconds, a.speedup)), flush=True)


if __name__ == "__main__":
    main()
