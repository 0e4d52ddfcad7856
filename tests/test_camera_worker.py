"""`companion camera` as a process against a Zenoh session opened here: one FeatureTracks per frame, ordered
shutdown on SIGTERM/SIGINT, reconnection after the subscriber side restarts, simulator frames, bad arguments.
Plus the worker's per-frame logic in process (live-camera time mapping, the latest-wins queue, video files)."""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from companion.adapters.tracks_codec import decode_tracks, encode_image
from companion.adapters.zenoh_io import ZenohConfig, image_key, open_session, tracks_key
from companion.camera.config import CameraWorkerConfig
from companion.camera.sources import CaptureSource, Frame, FrameSource, LatestQueue, SourceError, SourceSpec
from companion.camera.worker import CameraWorker
from companion.nav.types import TrackFrame

from .e2e_util import BIN, free_port, process, wait_until

W, H = 640, 480
N_FRAMES = 120
T0_NS = 1_700_000_000_123_456_789
DT_NS = 50_000_000


def texture(seed: int, h: int, w: int) -> np.ndarray:
    n = cv2.GaussianBlur(np.random.default_rng(seed).normal(size=(h, w)).astype(np.float32), (0, 0), 3.0)
    return cv2.normalize(n, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


BIG = texture(21, H + 200, W + 400)


def scene(i: int) -> np.ndarray:
    """A texture panning 2 px per frame."""
    return np.ascontiguousarray(BIG[100 : 100 + H, 2 * i : 2 * i + W])


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("frames")
    rows = ["#timestamp [ns],filename"]
    for i in range(N_FRAMES):
        name = f"{T0_NS + i * DT_NS}.png"
        cv2.imwrite(str(d / name), scene(i), [cv2.IMWRITE_PNG_COMPRESSION, 0])
        rows.append(f"{T0_NS + i * DT_NS},{name}")
    (d / "index.csv").write_text("\n".join(rows) + "\n")
    return d


class Listener:
    """The service's side: a peer listening on an endpoint, collecting decoded tracks."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.frames: list[TrackFrame] = []
        self.raw: list[bytes] = []
        self._lock = threading.Lock()
        self.session: zenoh.Session | None = None
        self.open()

    def _on(self, sample: zenoh.Sample) -> None:
        b = sample.payload.to_bytes()
        with self._lock:
            self.raw.append(b)
            self.frames.append(decode_tracks(b))

    def open(self) -> None:
        self.session = open_session(ZenohConfig(listen=[self.endpoint]))
        self.sub = self.session.declare_subscriber(tracks_key("uav1"), self._on)

    def close(self) -> None:
        if self.session is not None:
            self.sub.undeclare()
            self.session.close()
            self.session = None

    def count(self) -> int:
        with self._lock:
            return len(self.frames)


@contextlib.contextmanager
def listener() -> Iterator[Listener]:
    lst = Listener(f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}")
    try:
        yield lst
    finally:
        lst.close()


def stop(p: subprocess.Popen, sig: int = signal.SIGTERM) -> float:
    """Signal the process; the seconds it took to exit with status 0."""
    t = time.monotonic()
    p.send_signal(sig)
    rc = p.wait(timeout=5)
    assert rc == 0
    return time.monotonic() - t


def camera(*args: str) -> list[str]:
    return [str(BIN / "companion"), "camera", *args]


@pytest.mark.live
def test_dir_source_publishes_one_valid_message_per_frame(image_dir: Path, tmp_path: Path) -> None:
    log = tmp_path / "camera.log"
    with (
        listener() as lst,
        process(camera("--source", f"dir:{image_dir}", "--connect", lst.endpoint, "--wait-subscriber", "10"), log) as p,
    ):
        assert p.wait(timeout=30) == 0  # the source ends, the worker exits by itself
        assert wait_until(lambda: lst.count() == N_FRAMES, 2.0), lst.count()
    text = log.read_text()
    assert "Traceback" not in text and f"frames in {N_FRAMES} out {N_FRAMES}" in text
    times = [round(f.time_s * 1e6) for f in lst.frames]
    assert times == [(T0_NS + i * DT_NS) // 1000 for i in range(N_FRAMES)]  # the index's times, in order
    assert [f.seq for f in lst.frames] == list(range(N_FRAMES))
    assert min(len(f.ids) for f in lst.frames) >= 100
    assert all(f.sigma_norm == pytest.approx(1.0 / (320 / np.tan(np.radians(20)))) for f in lst.frames)
    # Ids persist: most of the first frame's tracks are still there 20 frames (40 px) later, moved by 40 px.
    a, b = lst.frames[0], lst.frames[20]
    _, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    assert len(ia) > 0.7 * len(a.ids)
    np.testing.assert_allclose((a.uv[ia, 0] - b.uv[ib, 0]) * (320 / np.tan(np.radians(20))), 40.0, atol=0.05)


@pytest.mark.live
def test_reconnects_after_the_service_side_restarts_and_stops_on_sigterm(image_dir: Path, tmp_path: Path) -> None:
    log = tmp_path / "camera.log"
    with (
        listener() as lst,
        process(
            camera("--source", f"dir:{image_dir}", "--fps", "20", "--connect", lst.endpoint, "--wait-subscriber", "10"),
            log,
        ) as p,
    ):
        assert wait_until(lambda: lst.count() >= 5, 10.0)
        lst.close()  # the service restarts: its session goes away and comes back on the same port
        time.sleep(0.3)
        before = lst.count()
        lst.open()
        t = time.monotonic()
        assert wait_until(lambda: lst.count() > before + 3, 8.0), "no tracks after the subscriber side restarted"
        print(f"\ntracks again {time.monotonic() - t:.2f} s after the restart")
        assert p.poll() is None
        assert stop(p, signal.SIGTERM) < 3.0
    text = log.read_text()
    assert "Traceback" not in text and "stopping:" in text
    seqs = [f.seq for f in lst.frames]
    assert seqs == sorted(seqs) and seqs[-1] < N_FRAMES - 1  # stopped early, in order


@pytest.mark.live
def test_sim_frames_come_back_as_tracks_with_their_time(tmp_path: Path) -> None:
    log = tmp_path / "camera.log"
    with listener() as lst:
        assert lst.session is not None
        pub = lst.session.declare_publisher(image_key("uav1"))
        with process(camera("--source", "sim", "--connect", lst.endpoint), log) as p:
            assert wait_until(lambda: pub.matching_status.matching, 10.0), "the worker never subscribed to images"
            sent = [1_000_000 + 100_000 * i for i in range(8)]
            for i, t_usec in enumerate(sent):
                pub.put(encode_image(t_usec, i, scene(i)))
                time.sleep(0.05)
            wait_until(lambda: lst.count() >= len(sent), 5.0)
            assert stop(p, signal.SIGINT) < 3.0
        pub.undeclare()
    got = [round(f.time_s * 1e6) for f in lst.frames]
    # Images are latest-wins: a loaded machine may drop some, but what comes back keeps its own time, in order.
    assert len(got) >= len(sent) // 2 and got == sorted(got) and set(got) <= set(sent), got
    assert all(len(f.ids) >= 100 for f in lst.frames)
    assert "Traceback" not in log.read_text()


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--source", "bogus"], "unknown source"),
        (["--source", "dir:/nonexistent"], "not found"),
        (["--config", "/nonexistent.toml"], "not found"),
        (["--connect", "localhost"], "zenoh.connect"),
        (["--max-frames", "0"], "--max-frames"),
        (["--fps", "x"], "--fps"),
        (["--vehicle", "a/b"], "vehicle"),
    ],
)
def test_bad_arguments_one_line_exit_2(args: list[str], fragment: str) -> None:
    r = subprocess.run(camera(*args), capture_output=True, text=True, timeout=20)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], r.stderr


def test_bad_config_file_one_line_exit_2(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[camera]\ndistortion = 'radtan'\ndistortion_coeffs = [0.1]\n")
    r = subprocess.run(camera("--config", str(p)), capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "'camera.distortion_coeffs'" in r.stderr


def test_live_frames_are_mapped_through_the_offset_file_or_skipped(tmp_path: Path) -> None:
    cfg = CameraWorkerConfig()
    cfg.time_offset_file = str(tmp_path / "time_offset.json")
    cfg.capture_delay_s = 0.02
    out: list[bytes] = []
    w = CameraWorker(cfg, "v4l2", out.append)
    mono = time.monotonic_ns()
    assert not w.handle(Frame(None, mono, scene(0)))  # no mapping known yet: skipped and counted
    assert w.skipped["no_time"] == 1 and not out
    offset = 5_000_000_000 - mono
    Path(cfg.time_offset_file).write_text(
        json.dumps({"offset_ns": offset, "updated_mono_ns": time.monotonic_ns(), "source": "TIMESYNC"})
    )
    w.timemap._last_read_ns = None  # as if a second had passed
    assert w.handle(Frame(None, mono + 50_000_000, scene(1)))
    f = decode_tracks(out[0])
    assert round(f.time_s * 1e6) == (mono + 50_000_000 - 20_000_000 + offset) // 1000  # minus capture_delay_s
    assert f.seq == 1 and len(f.ids) >= 100  # the skipped frame still took a sequence number
    assert "time fresh" in w.status(FrameSource(), 1.0)
    assert not w.handle(Frame(None, mono, np.zeros((10, 10), np.uint8)))  # wrong size: counted, not fatal
    assert w.skipped["bad_size"] == 1


def test_latest_queue_drops_the_oldest_and_counts() -> None:
    q = LatestQueue(2)
    for i in range(5):
        q.put(i)
    assert q.dropped == 3 and q.get(0.0) == 3 and q.get(0.0) == 4 and q.get(0.01) is None


def test_video_file_times_from_the_container(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H), False)
    for i in range(5):
        wr.write(scene(i))
    wr.release()
    src = CaptureSource(SourceSpec("video", str(path)))
    frames = [f for f in src.frames(threading.Event()) if f is not None]
    src.close()
    assert [f.time_usec for f in frames] == [0, 100_000, 200_000, 300_000, 400_000]
    assert frames[0].image.shape == (H, W) and frames[0].image.dtype == np.uint8


def test_a_camera_that_is_away_is_retried_quietly_not_an_exit(caplog: pytest.LogCaptureFixture) -> None:
    """A V4L2 device that is not there (not yet enumerated, unplugged): no SourceError (the daemon would exit and
    systemd restart it in a loop), the source retries, warns once and then at most every WARN_EVERY_S; the worker
    stays healthy for systemd (its loop runs) and its STATUS line says why there are no frames."""
    clock = [1000.0]
    with caplog.at_level(logging.DEBUG, logger="companion.camera"):
        src = CaptureSource(SourceSpec("v4l2", "/dev/video97"), clock=lambda: clock[0])
        src.RETRY_S = 0.0  # no waiting between attempts in a test
        assert src.waiting == "cannot open"
        stop = threading.Event()
        it = src.frames(stop)
        for _ in range(5):  # five more attempts within the minute: counted, debug only
            clock[0] += 10.0
            assert next(it) is None
        clock[0] += 20.0  # 70 s after the first warning: one more
        assert next(it) is None
        stop.set()
        assert list(it) == []
        src.close()
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 2 and all("v4l2 /dev/video97: cannot open; retrying every" in w for w in warnings)
    assert src.retries == 6 and "6 attempts failed" in warnings[1]
    w = CameraWorker(CameraWorkerConfig(), "v4l2", lambda _b: None)
    w.source = src
    assert w.systemd_state(0.0) == (True, True, "waiting for frames from the v4l2 source (cannot open, retrying)")
    w.arrivals.append(0.0)
    src.waiting = "no frames"
    assert w.systemd_state(100.0) == (True, True, "no frames from the v4l2 source for 100 s (no frames, retrying)")


def test_a_missing_video_file_is_still_one_clear_error() -> None:
    with pytest.raises(SourceError, match="video file not found"):
        CaptureSource(SourceSpec("video", "/nonexistent/clip.mp4"))
