"""The simulator's camera: the renderer's geometry and texture, OpenCV tracking on its frames, and
``companion-sitl --camera`` publishing frames and ideal tracks on Zenoh in lockstep with the MAVLink stream.

Every process and Zenoh session is started and stopped here, on 127.0.0.1 only.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import select
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from companion.adapters import tracks_codec
from companion.adapters.zenoh_io import ZenohConfig, image_key, open_session, tracks_key
from companion.proto import tracks_pb2
from sitl import mavlink_io as mio
from sitl.autopilot import MockAutopilot
from sitl.autopilot_score import CAMERA_OFF
from sitl.camera_stream import CameraStream
from sitl.faults import Fault
from sitl.render import GROUND, SKY, Pose, Renderer, RenderGeometry
from sitl.scenarios import camera_world, make_scenario, simulate
from sitl.sensors import project
from sitl.trajectory import Truth

from .e2e_util import free_port as _free_port
from .e2e_util import sitl_cmd

mavutil, mav2 = mio.mavutil, mio.mavlink
ROOT = Path(__file__).resolve().parents[1]
W, H = 640, 480


# ---- helpers -------------------------------------------------------------------------------------------------
def free_port(kind: int = socket.SOCK_STREAM) -> int:
    return _free_port(kind)


class World:
    """A scenario's truth, landmarks and renderer, as companion-sitl builds them for a seed."""

    def __init__(self, name: str, seed: int = 0, landmarks: bool = True) -> None:
        self.scenario = make_scenario(name)
        self.truth = Truth(self.scenario.trajectory)
        lm, _ = camera_world(self.scenario, seed, self.truth)
        self.landmarks = lm if landmarks else np.zeros((0, 3))
        self.renderer = Renderer.for_scenario(self.scenario, self.landmarks, seed)
        self.model = self.scenario.camera

    def render(self, t: float, seq: int = 1, geometry: bool = False) -> tuple[np.ndarray, RenderGeometry | None]:
        return self.renderer.render(self.truth.state([t]), seq, geometry)

    def pixels(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """sitl.sensors.project of the landmarks at t, in pixels: (indices, (N, 2))."""
        idx, uv = project(self.truth.state([t]), self.landmarks, self.model)
        return idx, uv * [self.model.fx_px, self.model.fy_px] + [self.model.cx_px, self.model.cy_px]


@pytest.fixture(scope="module")
def paper() -> World:
    return World("paper")


def visible_targets(world: World, t: float, max_depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Projected landmarks that the image really shows (not hidden by a nearer column), nearer than max_depth."""
    idx, px = world.pixels(t)
    _, geo = world.render(t, geometry=True)
    assert geo is not None
    seen, ids = geo.backproject(px)
    depth = Pose.from_truth(world.truth.state([t]), world.model).to_camera(world.landmarks[idx])[:, 2]
    inside = np.all((px > 12) & (px < [W - 12, H - 12]), axis=1)
    ok = (np.linalg.norm(seen - world.landmarks[idx], axis=1) < 1e-3) & (depth < max_depth_m) & inside
    c, r = np.rint(px[ok]).astype(int).T
    # The whole neighbourhood a corner detector looks at shows this target, not a column in front of it.
    ok[ok] = [bool(np.all(geo.ids[y - 4 : y + 5, x - 4 : x + 5] == k)) for x, y, k in zip(c, r, ids[ok], strict=True)]
    return idx[ok], px[ok]


# ---- (1) renderer --------------------------------------------------------------------------------------------
def test_landmarks_project_as_sensors_project(paper: World) -> None:
    for t in (0.5, 20.0, 47.3):
        idx, px = paper.pixels(t)
        mine, z = Pose.from_truth(paper.truth.state([t]), paper.model).project(paper.landmarks[idx])
        assert len(idx) > 50 and np.all(z > 1.0)
        assert np.abs(mine - px).max() < 1e-6  # the same pose math: agreement to round-off, not just < 0.5 px
    # ... and the image shows them there: each landmark is the X-corner of its target.
    img, _ = paper.render(20.0)
    idx, px = visible_targets(paper, 20.0, 80.0)
    assert len(idx) >= 15
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    found = cv2.cornerSubPix(img, px.astype(np.float32).reshape(-1, 1, 2) + 0.6, (3, 3), (-1, -1), crit)
    err = np.linalg.norm(found.reshape(-1, 2) - px, axis=1)
    assert np.median(err) < 0.15 and err.max() < 0.5, err


@pytest.mark.parametrize(("name", "t"), [("paper", 5.0), ("climb", 25.0)])
def test_horizon_where_the_geometry_says(name: str, t: float) -> None:
    world = World(name, landmarks=False)
    st = world.truth.state([t])
    roll, pitch = st.euler_rad[0, :2]
    assert abs(roll) < 1e-9 and (abs(pitch) < 1e-12 if name == "paper" else pitch > math.radians(7.9))
    img, _ = world.render(t)
    # The plane's vanishing line: for zero roll the row where the ray is horizontal, cy + f·tan(pitch).
    expected = world.model.cy_px + world.model.fy_px * math.tan(pitch)
    rows = img.mean(axis=1)  # the sky is ≥ 205 everywhere, the ground's rows average ≈ 110
    boundary = int(np.argmax(rows < 180.0))  # rows above it are sky
    assert abs(boundary - expected) <= 1.0, (boundary, expected)
    assert np.all(rows[: boundary - 1] > 200.0) and np.all(rows[boundary + 1 :] < 160.0)


def test_texture_below_the_horizon_and_on_columns(paper: World) -> None:
    bare = World("paper", landmarks=False)  # the walls hide most of the ground
    for world, t in ((paper, 5.0), (paper, 30.0), (bare, 5.0), (bare, 30.0)):
        img, geo = world.render(t, geometry=True)
        assert geo is not None
        n_ground = n_column = 0
        for r0 in range(0, H, 40):
            for c0 in range(0, W, 40):
                ids, cell = geo.ids[r0 : r0 + 40, c0 : c0 + 40], img[r0 : r0 + 40, c0 : c0 + 40].astype(float)
                if np.any(ids == SKY):
                    continue
                n_ground += int(np.all(ids == GROUND))
                n_column += int(np.all(ids >= 2))
                assert cell.std() > 6.0, (t, r0, c0, cell.std())  # pixel noise alone is 2
        assert n_ground + n_column >= 70 and (n_column >= 50 if world is paper else n_ground >= 70)
        assert np.all(geo.ids[H // 2 + 1 :] != SKY)  # level flight: nothing but ground and columns below


def test_render_is_deterministic(paper: World) -> None:
    a, _ = paper.render(12.3, seq=7)
    b, _ = World("paper").render(12.3, seq=7)  # a new renderer: textures come from the seed only
    c, _ = paper.render(12.3, seq=8)  # other pixel noise
    d, _ = World("paper", seed=1).render(12.3, seq=7)  # another world
    assert a.shape == (H, W) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    noise = a.astype(float) - c.astype(float)
    assert 1.5 < noise.std() * math.sqrt(0.5) < 2.5 and abs(noise.mean()) < 0.1
    assert np.abs(a.astype(int) - d.astype(int)).mean() > 10


# ---- (2) OpenCV tracks it ------------------------------------------------------------------------------------
def test_klt_motion_matches_the_geometry(paper: World) -> None:
    t1, t2 = 20.0, 20.1
    im1, geo1 = paper.render(t1, seq=200, geometry=True)
    im2, geo2 = paper.render(t2, seq=201, geometry=True)
    assert geo1 is not None and geo2 is not None
    p1 = cv2.goodFeaturesToTrack(im1, 500, 0.01, 7, blockSize=7)
    assert p1 is not None and len(p1) >= 150
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p2, st, _ = cv2.calcOpticalFlowPyrLK(im1, im2, p1, None, winSize=(21, 21), maxLevel=3, criteria=crit)
    p1, p2, ok = p1.reshape(-1, 2), p2.reshape(-1, 2), st.ravel() == 1
    # The 3-D point each corner shows, where the geometry puts it at t2, and whether it is still in view there.
    X, ids = geo1.backproject(p1)
    pred, _ = Pose.from_truth(paper.truth.state([t2]), paper.model).project(X)
    seen, _ = geo2.backproject(np.nan_to_num(pred))
    ok &= (ids >= 2) & (np.linalg.norm(seen - X, axis=1) < 0.05)
    ok &= np.all((p1 > 20) & (p1 < [W - 20, H - 20]), axis=1) & np.all((pred > 20) & (pred < [W - 20, H - 20]), axis=1)
    err = np.linalg.norm(p2 - pred, axis=1)[ok]
    flow = np.linalg.norm(p2 - p1, axis=1)[ok]
    assert ok.sum() >= 100 and np.median(flow) > 2.0  # real motion, on columns
    assert np.median(err) < 0.25 and np.percentile(err, 80) < 0.5, (np.median(err), np.percentile(err, 80))
    # The landmark centres themselves: LK from their projection at t1 lands on their projection at t2.
    idx, px = visible_targets(paper, t1, 100.0)
    idx2, px2 = paper.pixels(t2)
    _, i1, i2 = np.intersect1d(idx, idx2, return_indices=True)
    q, st, _ = cv2.calcOpticalFlowPyrLK(im1, im2, px[i1].astype(np.float32).reshape(-1, 1, 2), None,
                                        winSize=(15, 15), maxLevel=3, criteria=crit)  # fmt: skip
    e = np.linalg.norm(q.reshape(-1, 2) - px2[i2], axis=1)[st.ravel() == 1]
    assert len(e) >= 15 and np.median(e) < 0.2 and np.percentile(e, 90) < 0.5, e


# ---- (3) in process: lockstep with the MAVLink stream --------------------------------------------------------
class _Events:
    """A MAVLink link and a Zenoh session that write into one ordered event list."""

    fd = None
    address = "capture"

    def __init__(self) -> None:
        self.mav = mav2.MAVLink(self, srcSystem=1, srcComponent=1)
        self.events: list[tuple[str, Any]] = []
        self.parser = mav2.MAVLink(None)
        self.keys: list[str] = []

    def write(self, buf: bytes) -> None:
        self.events.append(("mav", bytes(buf)))

    def recv_msg(self) -> None:
        return None

    def declare_publisher(self, key: str, **kw: Any) -> Any:
        assert kw.get("congestion_control") is not None
        self.keys.append(key)
        events = self.events

        class Pub:
            def put(self, payload: bytes) -> None:
                events.append(("zenoh", payload))

            def undeclare(self) -> None:
                events.append(("undeclare", key))

        return Pub()


def _stream(mode: str | None, duration_s: float, faults: tuple[Fault, ...] = (), rate: float | None = None) -> _Events:
    ev = _Events()
    scn = make_scenario("paper", duration_s=duration_s)
    cam = (lambda truth: CameraStream(ev, scn, 5, truth, mode, "uavX", rate)) if mode else None  # type: ignore[arg-type]
    ap = MockAutopilot(ev, scn, 5, speedup=0, faults=faults, out=io.StringIO(), camera=cam)
    ap.drain_s = 0.0
    r = ap.run()
    if ap.camera is not None:
        ap.camera.close()
    ev.events.append(("score", r))
    return ev


def _lockstep(ev: _Events, decode: Any) -> list[int]:
    """Frame times, each checked to follow the RAW_IMU message of the same time."""
    last_imu, times = None, []
    for kind, x in ev.events:
        if kind == "mav":
            m = ev.parser.parse_char(x)
            if m is not None and m.get_type() == "RAW_IMU":
                last_imu = m.time_usec
        elif kind == "zenoh":
            t_us = decode(x)
            assert t_us == last_imu, (t_us, last_imu)
            times.append(t_us)
    return times


def test_frames_follow_their_imu_message_even_after_a_reboot() -> None:
    ev = _stream("frames", 1.2, (Fault("time_jump", 0.55),))
    assert ev.keys == ["sitl/uavX/camera/image"] and ev.events[-2] == ("undeclare", ev.keys[0])
    times = _lockstep(ev, lambda p: tracks_codec.decode_image(p)[0])
    before, after = list(range(100_000, 500_001, 100_000)), list(range(50_000, 650_001, 100_000))
    assert times == before + after  # boot time restarts at the reboot, 0.55 s of sim
    cam = ev.events[-1][1]["camera"]
    assert cam["mode"] == "frames" and cam["published"] == 12 and cam["rate_hz"] == 10.0
    assert 0 < cam["render_ms"]["median"] <= cam["render_ms"]["p99"]


def test_tracks_are_simulate_s_frames_and_leave_mavlink_untouched() -> None:
    ev = _stream("tracks", 3.0)
    msgs = [tracks_pb2.FeatureTracks.FromString(p) for k, p in ev.events if k == "zenoh"]
    sim = simulate(make_scenario("paper", duration_s=3.0), 5)
    assert len(msgs) == 30 and [m.seq for m in msgs] == [f.seq for f in sim.frames[1:]]
    for m, f in zip(msgs, sim.frames[1:], strict=True):
        assert m.time_usec == round(f.time_s * 1e6) and m.source == "sim-ideal" and m.sigma_px == 2.0
        assert m.fx_px == m.fy_px == make_scenario("paper").camera.fx_px == pytest.approx(879.19, abs=0.01)
        assert np.array_equal(np.array(m.track_id), f.ids) and np.array_equal(np.column_stack([m.u, m.v]), f.uv)
    _lockstep(ev, lambda p: tracks_pb2.FeatureTracks.FromString(p).time_usec)
    # The MAVLink bytes are those of a stream without a camera.
    plain = _stream(None, 3.0)
    assert [x for k, x in ev.events if k == "mav"] == [x for k, x in plain.events if k == "mav"]
    assert plain.events[-1][1]["camera"] == CAMERA_OFF


def test_camera_rate_that_does_not_divide_the_imu_rate() -> None:
    ev = _stream("tracks", 0.5, rate=30.0)
    msgs = [tracks_pb2.FeatureTracks.FromString(p) for k, p in ev.events if k == "zenoh"]
    assert [m.time_usec for m in msgs] == [33_333, 66_667, 100_000, 133_333, 166_667, 200_000, 233_333, 266_667,
                                           300_000, 333_333, 366_667, 400_000, 433_333, 466_667, 500_000]  # fmt: skip
    last_imu = None  # each one right after the first 100 Hz IMU epoch at or after its exposure (RAW_IMU: 50 Hz)
    for kind, x in ev.events:
        if kind == "mav" and (m := ev.parser.parse_char(x)) is not None and m.get_type() == "RAW_IMU":
            last_imu = m.time_usec
        elif kind == "zenoh":
            t = tracks_pb2.FeatureTracks.FromString(x).time_usec
            assert last_imu is not None and last_imu - 20_000 < t <= last_imu + 10_000


# ---- (4) companion-sitl on the wire --------------------------------------------------------------------------
@contextlib.contextmanager
def zenoh_listener(port: int, key: str) -> Iterator[tuple[Any, list[bytes]]]:
    """A Zenoh peer listening on 127.0.0.1:port that collects the payloads on ``key``."""
    session = open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    got: list[bytes] = []
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        with lock:
            got.append(bytes(sample.payload.to_bytes()))

    sub = session.declare_subscriber(key, on_sample)
    try:
        yield session, got
    finally:
        sub.undeclare()
        session.close()


def run_sitl(tmp_path: Path, zport: int, *args: str) -> tuple[int, list[int], str]:
    """companion-sitl to a MAVLink udpin receiver here; its exit code, the RAW_IMU time_usec values, output."""
    mport = free_port(socket.SOCK_DGRAM)
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mport}", source_system=1, source_component=197,
                                    dialect="ardupilotmega")  # fmt: skip
    rx.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    zenoh = ("--zenoh-connect", f"tcp/127.0.0.1:{zport}", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}")
    cmd = sitl_cmd("--link", f"udpout:127.0.0.1:{mport}", *zenoh, "--score", str(tmp_path / "score.json"), *args)
    out = open(tmp_path / "sitl.out", "w+")  # noqa: SIM115 - closed below, after the process
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    imu: list[int] = []
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if select.select([rx.port], [], [], 0.05)[0]:
                while (m := rx.recv_match(blocking=False)) is not None:
                    if m.get_type() == "RAW_IMU":
                        imu.append(m.time_usec)
            elif proc.poll() is not None:
                break
        rc = proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        rx.close()
        out.seek(0)
        text = out.read()
        out.close()
    return rc, imu, text


@pytest.mark.live
def test_frames_on_zenoh(tmp_path: Path) -> None:
    zport = free_port()
    with zenoh_listener(zport, image_key("uav1")) as (_, got):
        rc, imu, text = run_sitl(tmp_path, zport, "--camera", "frames", "--speedup", "10", "--duration", "3")
        time.sleep(0.2)
    assert rc == 1 and "Traceback" not in text, text  # no companion answered: exit 1 as always
    assert len(imu) == 150
    frames = [tracks_codec.decode_image(p) for p in got]
    times = [t for t, _, _ in frames]
    # DROP may lose a frame under congestion; on loopback at 10× nearly all must arrive, in order.
    assert len(frames) >= 27 and times == sorted(times) and set(times) <= set(imu)
    assert all(t == seq * 100_000 for t, seq, _ in frames)  # 10 Hz of sim time, seq = epoch index
    assert all(img.shape == (480, 640) and img.dtype == np.uint8 for _, _, img in frames)
    assert all(img.std() > 20 for _, _, img in frames)
    cam = json.loads((tmp_path / "score.json").read_text())["camera"]
    assert cam["mode"] == "frames" and cam["published"] == 30 and cam["rate_hz"] == 10.0
    assert cam["render_ms"]["median"] > 0 and "camera frames: 30 published on sitl/uav1/camera/image" in text


@pytest.mark.live
def test_tracks_on_zenoh_across_a_reboot(tmp_path: Path) -> None:
    zport = free_port()
    with zenoh_listener(zport, tracks_key("uav1")) as (_, got):
        args = ("--camera", "tracks", "--speedup", "10", "--duration", "3", "--fault", "time_jump:1.55")
        rc, imu, text = run_sitl(tmp_path, zport, *args)
        time.sleep(0.2)
    assert rc == 1 and "Traceback" not in text, text
    msgs = [tracks_pb2.FeatureTracks.FromString(p) for p in got]
    assert len(msgs) >= 27 and all(len(m.track_id) >= 50 for m in msgs)
    assert all(m.sigma_px == 2.0 and m.source == "sim-ideal" and m.version == 1 for m in msgs)
    times = [m.time_usec for m in msgs]
    assert set(times) <= set(imu) and 50_000 in times and 1_500_000 in times  # boot time restarts at 1.55 s sim
    frames = [tracks_codec.decode_tracks(p) for p in got]
    assert all(np.all(np.abs(f.uv) < 0.5) for f in frames)  # normalized coordinates inside the 40° view


@pytest.mark.live
def test_camera_off_opens_no_zenoh(tmp_path: Path) -> None:
    zport = free_port()
    with zenoh_listener(zport, "**") as (session, got):
        peers: list[Any] = []
        done = threading.Event()

        def watch() -> None:  # a peer that connected would show here while companion-sitl runs
            while not done.wait(0.05):
                peers.extend(session.info.peers_zid())

        t = threading.Thread(target=watch, daemon=True)
        t.start()
        rc, imu, _ = run_sitl(tmp_path, zport, "--speedup", "10", "--duration", "2")
        done.set()
        t.join(10)
    assert rc == 1 and len(imu) == 100
    assert got == [] and peers == []


def test_bad_camera_arguments_exit_2_with_one_line() -> None:
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    busy = held.getsockname()[1]
    base = ["--duration", "1", "--link", f"udpout:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"]
    cases = [
        ["--camera-rate", "5"],
        ["--camera-rate", "31"],
        ["--camera-rate", "nan"],
        ["--camera", "video"],
        ["--vehicle", "a/b"],
        ["--camera", "frames", "--zenoh-listen", f"tcp/127.0.0.1:{busy}"],
        ["--camera", "tracks", "--zenoh-listen", "tcp/127.0.0.1:99999"],
        ["--camera", "frames", "--zenoh-connect", "nonsense"],
    ]
    try:
        procs = [subprocess.Popen(sitl_cmd(*base, *c), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for c in cases]  # fmt: skip
        for c, p in zip(cases, procs, strict=True):
            out, err = p.communicate(timeout=30)
            assert p.returncode == 2, (c, out, err)
            assert out == "" and err.count("\n") == 1 and err.startswith("companion-sitl: error:"), (c, err)
            assert ".rs:" not in err, err
    finally:
        held.close()


@pytest.mark.live
def test_sigterm_closes_camera_and_session_in_order(tmp_path: Path) -> None:
    zport = free_port()
    with zenoh_listener(zport, image_key("uav1")) as (_, got):
        score = tmp_path / "s.json"
        args = ("--camera", "frames", "--duration", "60", "--link", f"udpout:127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
                "--zenoh-connect", f"tcp/127.0.0.1:{zport}", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}",
                "--score", str(score))  # fmt: skip
        out = open(tmp_path / "sitl.out", "w+")  # noqa: SIM115 - closed below, after the process
        proc = subprocess.Popen(sitl_cmd(*args), stdout=out, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        try:
            deadline = time.monotonic() + 20.0
            while "sim " not in (tmp_path / "sitl.out").read_text() and time.monotonic() < deadline:
                time.sleep(0.05)  # the first status line: streaming, frames going out
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10) == 1
            elapsed = time.monotonic() - t0
            print(f"\nSIGTERM to exit {elapsed:.2f} s")
            assert elapsed < 3.0  # measured 0.64–1.33 s, 6 runs beside a full clean-clone suite (load 6)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            out.close()
    text = (tmp_path / "sitl.out").read_text()
    assert "Traceback" not in text and "no estimate arrived" in text
    cam = json.loads(score.read_text())["camera"]
    assert cam["published"] >= 5 and len(got) >= 5
