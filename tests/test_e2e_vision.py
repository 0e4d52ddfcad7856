"""The whole mission live: simulator → (rendered frames → OpenCV tracker) → Zenoh → service → MAVLink → scored.

Separate processes on loopback; Zenoh endpoints on free ports. The paper scenario, 60 s.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from .e2e_util import BIN, SERVICE_READY_LINE, free_port, process, wait_for_line


class SimClock:
    """companion-sitl's sim time, read from the status lines in its log ("sim   31.0 s  x2.0 ...", one per wall
    second) and extrapolated from the newest one at the speed-up it reports (for at most 1.5 s of wall time)."""

    LINE = re.compile(rb"^sim\s+([0-9.]+) s\s+x([0-9.]+)", re.M)

    def __init__(self, log: Path) -> None:
        self.log, self.pos, self.tail = log, 0, b""
        self.last: tuple[float, float, float] | None = None  # (sim s, speed-up, wall when first seen)

    def now(self) -> float | None:
        try:
            with self.log.open("rb") as f:
                f.seek(self.pos)
                data = f.read()
        except OSError:
            data = b""
        self.pos += len(data)
        text = self.tail + data
        cut = text.rfind(b"\n") + 1
        self.tail = text[cut:]
        lines = list(self.LINE.finditer(text[:cut]))
        if lines:
            self.last = (float(lines[-1][1]), float(lines[-1][2]), time.monotonic())
        if self.last is None:
            return None
        t, x, wall = self.last
        return t + x * min(time.monotonic() - wall, 1.5)

    def wait_for(self, t_s: float, sim: subprocess.Popen, timeout_s: float = 120.0) -> float:
        """Sleep until sim time ``t_s``; returns the sim time then. Fails if the simulator exits first."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            now = self.now()
            if now is not None and now >= t_s:
                return now
            assert sim.poll() is None, f"the simulator exited (status {sim.returncode}) before sim {t_s} s"
            time.sleep(0.02)
        raise AssertionError(f"sim time {t_s} s not reached in {timeout_s} s")


_YAW_ERR = re.compile(r"^sim\s+([0-9.]+) s.*err yaw ([-+0-9.]+)", re.M)  # the simulator's status lines


def _mcap_messages(rec_dir: Path, topic: str):
    from mcap.reader import make_reader

    for path in sorted(rec_dir.glob("*.mcap")):
        with path.open("rb") as f:
            for _, _, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False):
                yield m.data


def _ports() -> tuple[int, int, int]:
    return free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)


def _companion(tmp: Path, mport: int, zport: int) -> list[str]:
    return [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{mport}", "--zenoh-listen",
            f"tcp/127.0.0.1:{zport}", "--record-dir", str(tmp / "rec"),
            "--health-file", str(tmp / "health.json"), "--imu-profile", "paper-raw-imu"]  # fmt: skip


def _sitl(tmp: Path, mport: int, zport: int, sport: int, camera: str, speedup: float) -> list[str]:
    return [str(BIN / "companion-sitl"), "--scenario", "paper", "--link", f"udpout:127.0.0.1:{mport}",
            "--speedup", str(speedup), "--duration", "60", "--camera", camera, "--zenoh-connect",
            f"tcp/127.0.0.1:{zport}", "--zenoh-listen", f"tcp/127.0.0.1:{sport}",
            "--score", str(tmp / "score.json")]  # fmt: skip


def _camera(zport: int, sport: int) -> list[str]:
    return [str(BIN / "companion"), "camera", "--source", "sim", "--connect", f"tcp/127.0.0.1:{zport}",
            "--connect", f"tcp/127.0.0.1:{sport}"]  # fmt: skip


@pytest.mark.live
def test_ideal_tracks_yaw(tmp_path: Path) -> None:
    """--camera tracks separates tracking error from filter error: yaw RMS over 20–60 s ≤ 0.3°.

    Identical runs used to spread 0.14–0.41°, for two reasons: the service's first SET_MESSAGE_INTERVAL went out up
    to 1 s (wall) after it first heard the autopilot, so the simulator streamed its default 50 Hz IMU for a variable
    0.3–3 s of sim time before the requested 100 Hz; and the vision keyframe rule decided on millimetres of baseline,
    so that timing picked different keyframes. Now the request goes out on the first HEARTBEAT and the keyframe is
    the frame whose baseline is nearest the target. Measured on the shared 2-core machine (load average 5–8): with
    a target baseline of 11 m, 0.230, 0.237, 0.232° (53 updates fused); with 16.5 m, 0.17–0.27° over five runs
    alone and 0.14–0.15° beside the file's other tests (-n 2), 34–37 fused. Without vision the heading does not
    converge (8° and more)."""
    mport, zport, sport = _ports()
    with process(_companion(tmp_path, mport, zport), tmp_path / "companion.log") as comp:
        wait_for_line(tmp_path / "companion.log", SERVICE_READY_LINE, comp)
        r = subprocess.run(_sitl(tmp_path, mport, zport, sport, "tracks", 4.0), capture_output=True, timeout=120)
        assert r.returncode == 0, r.stdout[-2000:]
        time.sleep(0.5)
    s = json.loads((tmp_path / "score.json").read_text())
    h = json.loads((tmp_path / "health.json").read_text())
    print(f"\nideal tracks: {s['attitude']}, vision fused {h['navigator']['vision.fused']}")
    assert h["navigator"]["vision.fused"] > 30
    assert s["attitude"]["yaw_rms_deg"] <= 0.3, s["attitude"]
    assert s["attitude"]["roll_rms_deg"] <= 0.3 and s["attitude"]["pitch_rms_deg"] <= 0.3


@pytest.mark.live
@pytest.mark.parametrize("restart", [False, True], ids=["steady", "worker_killed_30s_restarted_40s"])
def test_rendered_frames_through_the_real_tracker(tmp_path: Path, restart: bool) -> None:
    """With the real tracker in the loop: heading < 1° from 20 s on, yaw RMS ≤ 0.5° over 20–60 s.

    The restart case SIGKILLs the camera worker at sim 30 s and starts a new one at sim 40 s, both timed on the
    simulator's clock (its status lines), and checks that the flight goes on, in the service's recording that the
    tracks stopped and resumed there and that vision updates were fused again after 40 s, and in its health that
    the gap was counted. Heading is not observable in straight flight without vision, so it drifts through the
    outage (to about 1° on a loaded machine, where fewer updates were fused before it): the bounds there are the
    drift's, max |yaw| < 1.5°, and the recovery's, |yaw error| < 0.5° on every status line from sim 50 s on."""
    from companion.proto import tracks_pb2

    mport, zport, sport = _ports()
    speedup = 2.0
    kill_at = restart_at = None
    with process(_companion(tmp_path, mport, zport), tmp_path / "companion.log") as comp:
        wait_for_line(tmp_path / "companion.log", SERVICE_READY_LINE, comp)
        sim_log = tmp_path / "sitl.log"
        with process(_sitl(tmp_path, mport, zport, sport, "frames", speedup), sim_log) as sim:
            if not restart:
                with process(_camera(zport, sport), tmp_path / "camera1.log"):
                    sim.wait(timeout=120)
            else:
                clock = SimClock(sim_log)
                with process(_camera(zport, sport), tmp_path / "camera1.log") as cam:
                    kill_at = clock.wait_for(30.0, sim)
                    os.killpg(cam.pid, signal.SIGKILL)  # its own session (process()): the worker alone
                    cam.wait()
                assert cam.returncode == -signal.SIGKILL
                restart_at = clock.wait_for(40.0, sim)
                with process(_camera(zport, sport), tmp_path / "camera2.log"):
                    sim.wait(timeout=120)
        time.sleep(0.5)
    assert sim.returncode == 0, sim_log.read_text()[-2000:]
    s = json.loads((tmp_path / "score.json").read_text())
    h = json.loads((tmp_path / "health.json").read_text())
    a = s["attitude"]
    print(f"\nframes ({'restart' if restart else 'steady'}): {a}, vision {h['navigator'].get('vision.fused')}")
    assert h["navigator"]["vision.fused"] > 20
    assert s["rates_hz"]["ATTITUDE"] == pytest.approx(50.0, rel=0.05)  # the flight goes on
    if not restart:
        assert a["yaw_abs_max_deg"] < 1.0 and a["yaw_rms_deg"] <= 0.5, a  # heading < 1° from 20 s on
    else:
        assert a["yaw_abs_max_deg"] < 1.5, a  # the drift through the 10 s without vision
        errs = [(float(m[1]), float(m[2])) for m in _YAW_ERR.finditer(sim_log.read_text())]
        late = [abs(e) for t, e in errs if t >= 50.0]
        assert late and max(late) < 0.5, errs[-15:]  # and the heading is back after the restart
        rec = tmp_path / "rec"
        t_tracks = sorted(
            tracks_pb2.FeatureTracks.FromString(d).time_usec * 1e-6 for d in _mcap_messages(rec, "/camera/tracks")
        )
        before = [t for t in t_tracks if t < 35.0]
        after = [t for t in t_tracks if t >= 35.0]
        vision = [json.loads(d) for d in _mcap_messages(rec, "/aid/vision")]
        fused_after = [v["time_s"] for v in vision if v["fused"] and v["time_s"] > 40.0]
        first_fused = fused_after[0] if fused_after else None
        print(
            f"killed at sim {kill_at:.2f} s (last frame {before[-1]:.2f} s), restarted at sim {restart_at:.2f} s "
            f"(first frame {after[0]:.2f} s); gaps {h['service'].get('tracks.gap', 0)}; "
            f"vision fused after 40 s: {len(fused_after)}, the first at {first_fused}"
        )
        assert 28.5 <= before[-1] <= 31.5, before[-3:]  # the worker died at sim 30 s ...
        assert after[0] >= 40.0, after[:3]  # ... and its successor started at sim 40 s
        assert h["service"].get("tracks.gap", 0) >= 1  # the silence is counted
        assert len(fused_after) >= 3, vision[-5:]  # vision updates fused again after the restart
