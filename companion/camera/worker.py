"""``companion camera``: frames from a source → KLT tracks → one FeatureTracks message per frame on Zenoh.

One thread does the work (read, track, publish); the only other thread is Zenoh's, which for the ``sim`` source
just enqueues images. SIGINT/SIGTERM set an event; the loop then closes the source, the publisher and the
session in that order (an open callback subscriber would otherwise keep the process from exiting).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import statistics
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from types import FrameType
from typing import Any

from companion.adapters.sdnotify import SdNotify, SystemdReporter
from companion.adapters.tracks_codec import encode_tracks
from companion.adapters.zenoh_io import image_key, open_session, tracks_key

from .config import CameraWorkerConfig
from .sources import Frame, FrameSource, SourceError, SourceSpec, open_source, parse_source
from .timemap import TimeMap
from .tracker import Tracker

log = logging.getLogger("companion.camera")

QUIET_STATUS_S = 60.0  # the periodic status line without frames: at most this often [s]


class CameraWorker:
    """Per-frame work and counters, independent of Zenoh (``publish`` takes the encoded message)."""

    def __init__(self, cfg: CameraWorkerConfig, kind: str, publish: Callable[[bytes], None]) -> None:
        self.cfg = cfg
        self.kind = kind
        self.publish = publish
        self.tracker = Tracker(cfg.camera, cfg.tracker)
        self.timemap = TimeMap(cfg.time_offset_file, cfg.time_offset_max_age_s)
        self.capture_delay_ns = round(cfg.capture_delay_s * 1e9)
        self.seq = 0
        self.frames_in = 0
        self.frames_out = 0
        self.skipped: Counter[str] = Counter()  # no_time, bad_size
        self.stale_time = 0  # frames published with a mapping older than time_offset_max_age_s
        self._track_ms: deque[float] = deque(maxlen=200)
        self._tracks: deque[int] = deque(maxlen=200)
        self._warned_size = False
        self.arrivals: deque[float] = deque(maxlen=30)  # host monotonic times of the last frames from the source
        self.source: FrameSource | None = None  # set by the daemon: its state goes into systemd's STATUS line

    def handle(self, frame: Frame) -> bool:
        """Track and publish one frame; False when it was skipped (and counted)."""
        self.frames_in += 1
        seq = self.seq
        self.seq += 1  # counts skipped frames too, so receivers see the gap
        t_usec = frame.time_usec
        if t_usec is None:
            t_usec = self.timemap.to_time_usec(frame.capture_mono_ns - self.capture_delay_ns)
            if t_usec is None:
                self.skipped["no_time"] += 1
                return False
            if self.timemap.state() == "stale":
                self.stale_time += 1
        t0 = time.perf_counter()
        try:
            res = self.tracker.step(frame.image)
        except ValueError as e:
            self.skipped["bad_size"] += 1
            if not self._warned_size:
                log.warning("%s; frames dropped", e)
                self._warned_size = True
            return False
        msg = encode_tracks(
            t_usec,
            res.ids,
            res.uv,
            self.cfg.camera.sigma_px,
            self.cfg.camera.fx_px,
            self.cfg.camera.fy_px,
            seq,
            camera_id=self.cfg.camera.camera_id,
            source=self.kind,
            capture_mono_ns=frame.capture_mono_ns,
        )
        self._track_ms.append((time.perf_counter() - t0) * 1e3)
        self._tracks.append(len(res.ids))
        self.publish(msg)
        self.frames_out += 1
        return True

    def systemd_state(self, now: float) -> tuple[bool, bool, str]:
        """(ready, healthy, status) for systemd: ready from the start (the session is open when this is first
        asked); healthy (WATCHDOG=1) while this loop runs, frames or not: a camera that is away (unplugged, not
        yet enumerated, giving nothing) is a state the STATUS line names, and a restart would not bring it back.
        ``source``: where the source says why it gives no frames (:attr:`CaptureSource.waiting`)."""
        why = getattr(self.source, "waiting", None)
        note = f" ({why}, retrying)" if why else ""
        if not self.arrivals:
            return True, True, f"waiting for frames from the {self.kind} source{note}"
        silent = now - self.arrivals[-1]
        if silent > self.cfg.frame_timeout_s:
            return True, True, f"no frames from the {self.kind} source for {silent:.0f} s{note}"
        a = self.arrivals
        fps = (len(a) - 1) / (a[-1] - a[0]) if len(a) > 1 and a[-1] > a[0] else 0.0
        tracks = statistics.median(self._tracks) if self._tracks else 0
        text = f"tracking, {fps:.0f} fps, {tracks:.0f} tracks/frame"
        if self.kind not in ("dir", "video", "sim"):
            text += f", time {self.timemap.state()}"
        if self.skipped:
            text += ", skipped " + ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items()))
        return True, True, text

    def status(self, source: FrameSource, fps: float, subscribed: bool | None = None) -> str:
        ms = f"{statistics.median(self._track_ms):.1f}" if self._track_ms else "-"
        tracks = statistics.median(self._tracks) if self._tracks else 0
        dropped = source.dropped + source.bad + sum(self.skipped.values())
        parts = f"queue {source.dropped}, bad {source.bad}, no_time {self.skipped['no_time']}"
        parts += f", bad_size {self.skipped['bad_size']}"
        extra = ""
        if self.kind not in ("dir", "video", "sim"):
            extra = f", time {self.timemap.state()} ({self.stale_time} frames on a stale mapping)"
        if subscribed is not None:
            extra += f", subscriber {'yes' if subscribed else 'none'}"
        return (
            f"camera: frames in {self.frames_in} out {self.frames_out}, {fps:.1f} fps, {tracks:.0f} tracks/frame, "
            f"dropped {dropped} ({parts}), tracking {ms} ms/frame (median){extra}"
        )


def install_stop_handlers() -> tuple[threading.Event, dict[int, object]]:
    """SIGINT/SIGTERM set the returned event (no KeyboardInterrupt); also returns the handlers replaced."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    return stop, {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}


def run_worker(cfg: CameraWorkerConfig, max_frames: int | None = None, stop: threading.Event | None = None) -> int:
    """Run until the source ends, ``max_frames`` frames were published, or ``stop`` is set (by default by
    SIGINT/SIGTERM). Returns the exit status: 0, or 2 with one line on stderr for a source or Zenoh problem."""
    if stop is not None:
        return _run(cfg, max_frames, stop)
    stop, old = install_stop_handlers()
    try:
        return _run(cfg, max_frames, stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)  # type: ignore[arg-type]


def _fail(msg: str) -> int:
    print(f"companion: error: {msg}", file=sys.stderr, flush=True)
    return 2


def _run(cfg: CameraWorkerConfig, max_frames: int | None, stop: threading.Event) -> int:
    import zenoh

    try:
        spec: SourceSpec = parse_source(cfg.source)
        # Cameras and files are opened before Zenoh, so a wrong path fails at once with one line.
        source = None if spec.kind == "sim" else open_source(spec, fps=cfg.fps)
    except SourceError as e:
        return _fail(str(e))
    try:
        session = open_session(cfg.zenoh.session_config())
    except Exception as e:  # ValueError from open_session; zenoh.ZError from a config value it inserts unchecked
        if source is not None:
            source.close()
        return _fail(str(e).split(" at /")[0].splitlines()[0])
    pub = None
    sd: SystemdReporter | None = None
    try:
        # Tracks are latest-wins: a frame that waits behind a congested link is worth less than one dropped,
        # so the publisher drops instead of blocking the tracker; high priority keeps them ahead of bulk data.
        pub = session.declare_publisher(
            tracks_key(cfg.vehicle),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA_HIGH,
        )
        if source is None:
            source = open_source(spec, session=session, key=image_key(cfg.vehicle), queue_size=cfg.sim_queue_size)
        worker = CameraWorker(cfg, spec.kind, pub.put)
        worker.source = source
        log.info(
            "camera: %s source %s, %dx%d, publishing %s via %s",
            spec.kind,
            spec.arg or image_key(cfg.vehicle),
            cfg.camera.width_px,
            cfg.camera.height_px,
            tracks_key(cfg.vehicle),
            ", ".join(cfg.zenoh.connect + cfg.zenoh.listen),
        )
        sd = SystemdReporter(SdNotify(), worker.systemd_state)  # READY=1 now: session and source are open
        sd.tick(time.monotonic())
        _wait_subscriber(pub, cfg, stop)
        start = last_status = time.monotonic()
        last_out = last_in = 0
        for frame in source.frames(stop):
            if frame is not None:
                worker.handle(frame)
                worker.arrivals.append(time.monotonic())
            now = time.monotonic()
            sd.tick(now)
            # The status line while frames come; without any, at most every QUIET_STATUS_S (a camera away for
            # hours is one line a minute, and the source's own warning says why).
            idle = worker.frames_in == last_in
            if now - last_status >= (max(cfg.status_interval_s, QUIET_STATUS_S) if idle else cfg.status_interval_s):
                fps_now = (worker.frames_out - last_out) / (now - last_status)
                log.info(worker.status(source, fps_now, pub.matching_status.matching))
                last_status, last_out, last_in = now, worker.frames_out, worker.frames_in
            if stop.is_set() or (max_frames is not None and worker.frames_out >= max_frames):
                break
        fps = worker.frames_out / max(time.monotonic() - start, 1e-9)
    finally:
        if sd is not None:
            sd.stopping()
            if sd.sd.failures:
                log.warning("camera: %d systemd notifications failed", sd.sd.failures)
        # Ordered shutdown: nothing more comes in, then nothing more goes out, then the session.
        if source is not None:
            with contextlib.suppress(Exception):
                source.close()
        if pub is not None:
            with contextlib.suppress(Exception):
                pub.undeclare()
        with contextlib.suppress(Exception):
            session.close()
    assert source is not None
    log.info("stopping: %s", worker.status(source, fps))
    return 0


def _wait_subscriber(pub: Any, cfg: CameraWorkerConfig, stop: threading.Event) -> None:
    """For finite sources (files, directories): frames published before anyone listens are lost."""
    if cfg.wait_subscriber_s <= 0:
        return
    deadline = time.monotonic() + cfg.wait_subscriber_s
    while not pub.matching_status.matching and time.monotonic() < deadline and not stop.wait(0.01):
        pass
    if not pub.matching_status.matching and not stop.is_set():
        log.warning("camera: no subscriber on %s after %.1f s", tracks_key(cfg.vehicle), cfg.wait_subscriber_s)
