"""The whole mission live: simulator → (rendered frames → OpenCV tracker) → Zenoh → service → MAVLink → scored.

Separate processes on loopback; Zenoh endpoints on free ports. The paper scenario, 60 s.
"""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

import pytest

from .e2e_util import BIN, free_port, process


def _ports() -> tuple[int, int, int]:
    return free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)


def _companion(tmp: Path, mport: int, zport: int) -> list[str]:
    return [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{mport}", "--zenoh-listen",
            f"tcp/127.0.0.1:{zport}", "--record-dir", str(tmp / "rec"),
            "--health-file", str(tmp / "health.json")]  # fmt: skip


def _sitl(tmp: Path, mport: int, zport: int, sport: int, camera: str, speedup: float) -> list[str]:
    return [str(BIN / "companion-sitl"), "--scenario", "paper", "--link", f"udpout:127.0.0.1:{mport}",
            "--speedup", str(speedup), "--duration", "60", "--camera", camera, "--zenoh-connect",
            f"tcp/127.0.0.1:{zport}", "--zenoh-listen", f"tcp/127.0.0.1:{sport}",
            "--score", str(tmp / "score.json")]  # fmt: skip


def _camera(zport: int, sport: int) -> list[str]:
    return [str(BIN / "companion"), "camera", "--source", "sim", "--connect", f"tcp/127.0.0.1:{zport}",
            "--connect", f"tcp/127.0.0.1:{sport}"]  # fmt: skip


def test_ideal_tracks_yaw(tmp_path: Path) -> None:
    """--camera tracks separates tracking error from filter error: yaw RMS over 20–60 s ≤ 0.6°.

    Offline the paper run gives 0.16° (seed 0); live, which frames become keyframes depends on timing, and yaw RMS
    spread 0.14–0.41° over repeated runs of this same command (seed and all), so the bound is 0.6°. Without vision
    the heading does not converge (8° and more), which this still catches."""
    mport, zport, sport = _ports()
    with process(_companion(tmp_path, mport, zport), tmp_path / "companion.log"):
        time.sleep(1.5)
        r = subprocess.run(_sitl(tmp_path, mport, zport, sport, "tracks", 4.0), capture_output=True, timeout=120)
        assert r.returncode == 0, r.stdout[-2000:]
        time.sleep(0.5)
    s = json.loads((tmp_path / "score.json").read_text())
    h = json.loads((tmp_path / "health.json").read_text())
    assert h["navigator"]["vision.fused"] > 30
    assert s["attitude"]["yaw_rms_deg"] <= 0.6, s["attitude"]
    assert s["attitude"]["roll_rms_deg"] <= 0.3 and s["attitude"]["pitch_rms_deg"] <= 0.3


@pytest.mark.parametrize("restart", [False, True], ids=["steady", "worker_killed_30s_restarted_40s"])
def test_rendered_frames_through_the_real_tracker(tmp_path: Path, restart: bool) -> None:
    mport, zport, sport = _ports()
    speedup = 2.0
    with process(_companion(tmp_path, mport, zport), tmp_path / "companion.log"):
        time.sleep(1.5)
        sim = subprocess.Popen(_sitl(tmp_path, mport, zport, sport, "frames", speedup), stdout=subprocess.DEVNULL,
                               stderr=subprocess.STDOUT)  # fmt: skip
        try:
            time.sleep(0.5)
            t0 = time.monotonic()
            if not restart:
                with process(_camera(zport, sport), tmp_path / "camera1.log"):
                    sim.wait(timeout=120)
            else:
                with process(_camera(zport, sport), tmp_path / "camera1.log"):
                    time.sleep(max(0.0, 30.0 / speedup - (time.monotonic() - t0)))
                time.sleep(max(0.0, 40.0 / speedup - (time.monotonic() - t0)))
                with process(_camera(zport, sport), tmp_path / "camera2.log"):
                    sim.wait(timeout=120)
        finally:
            if sim.poll() is None:
                sim.kill()
        time.sleep(0.5)
    assert sim.returncode == 0
    s = json.loads((tmp_path / "score.json").read_text())
    h = json.loads((tmp_path / "health.json").read_text())
    a = s["attitude"]
    print(f"\nframes ({'restart' if restart else 'steady'}): {a}, vision {h['navigator'].get('vision.fused')}")
    assert a["yaw_abs_max_deg"] < 1.0 and a["yaw_rms_deg"] <= 0.5, a  # heading < 1° from 20 s on
    assert h["navigator"]["vision.fused"] > 20
    if restart:
        assert h["service"].get("tracks.gap", 0) >= 1  # the silence is counted
        assert h["aid_sources"]["vision"]["time_s"] > 50.0  # and vision is fused again after the restart
