"""Frame sources: V4L2 and GStreamer cameras, video files, image directories with a time index, the simulator.

Every source yields :class:`Frame` ``(time_usec, capture_mono_ns, image)``: ``time_usec`` on the autopilot
clock when the source knows it (simulator frames, an index), relative to the file's start for video files,
None for live cameras (the worker maps ``capture_mono_ns`` through :class:`~.timemap.TimeMap`);
``capture_mono_ns`` is the host monotonic time the image became available; ``image`` is gray uint8.
Sources yield None when nothing arrived for a while, so the caller stays responsive to signals and logging.
"""

from __future__ import annotations

import csv
import logging
import math
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.adapters.tracks_codec import TrackDecodeError, decode_image

log = logging.getLogger("companion.camera")

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm")
IDLE_S = 0.1  # the longest a source blocks without yielding


class SourceError(ValueError):
    """A source that cannot be used, as one line naming it."""


class Frame(NamedTuple):
    time_usec: int | None
    capture_mono_ns: int
    image: NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class SourceSpec:
    kind: str  # "v4l2" | "gst" | "video" | "dir" | "sim"; also the `source` field of each message
    arg: str


def parse_source(spec: str) -> SourceSpec:
    """``v4l2:DEVICE``, ``gst:PIPELINE``, ``dir:PATH``, ``sim``, ``file:PATH`` or a path ending in a video suffix."""
    if spec == "sim":
        return SourceSpec("sim", "")
    for prefix, kind in (("v4l2:", "v4l2"), ("gst:", "gst"), ("dir:", "dir"), ("file:", "video")):
        if spec.startswith(prefix):
            arg = spec[len(prefix) :]
            if not arg:
                raise SourceError(f"source {spec!r} needs something after {prefix!r}")
            return SourceSpec(kind, arg)
    if spec.lower().endswith(VIDEO_SUFFIXES):
        return SourceSpec("video", spec)
    raise SourceError(
        f"unknown source {spec!r}: expected v4l2:DEVICE, gst:PIPELINE, dir:PATH, sim or a video file "
        f"({', '.join(VIDEO_SUFFIXES)})"
    )


def _gray(img: NDArray[Any]) -> NDArray[np.uint8]:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / 65535.0) if img.dtype == np.uint16 else img.astype(np.uint8)
    return img


class _Pacer:
    """Releases frames at a fixed rate (0: as fast as they come), waiting on the stop event."""

    def __init__(self, fps: float) -> None:
        self.period_ns = int(1e9 / fps) if fps > 0 else 0
        self._next: int | None = None

    def wait(self, stop: threading.Event) -> bool:
        """False when stopped while waiting."""
        if not self.period_ns:
            return not stop.is_set()
        now = time.monotonic_ns()
        self._next = now if self._next is None else max(self._next + self.period_ns, now - self.period_ns)
        if self._next > now:
            return not stop.wait((self._next - now) / 1e9)
        return not stop.is_set()


class FrameSource:
    """Base: counters every source keeps."""

    kind = ""

    def __init__(self) -> None:
        self.dropped = 0  # frames lost before the worker saw them (queue overflow)
        self.bad = 0  # frames that could not be read or decoded

    def frames(self, stop: threading.Event) -> Iterator[Frame | None]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class CaptureSource(FrameSource):
    """cv2.VideoCapture: a V4L2 device, a GStreamer pipeline, or a video file.

    A live camera (v4l2, gst) that cannot be opened, or stops delivering frames, is not an error: a USB camera
    enumerates late, a cable comes loose, and exiting would only have systemd restart the worker in a loop. The
    source then reopens every :attr:`RETRY_S`, says why in :attr:`waiting`, and warns once, then at most every
    :attr:`WARN_EVERY_S` (the attempts in between are counted in :attr:`retries`). A video file that is not there
    is a clear error (:class:`SourceError`)."""

    RETRY_S = 1.0  # reopen a live camera this often while it is away [s]
    WARN_EVERY_S = 60.0  # repeat the warning about it at most this often [s]
    READ_TIMEOUT_MS = 2000  # a live read blocks at most this long (OpenCV's V4L2 default, 10 s, is WatchdogSec)

    def __init__(self, spec: SourceSpec, fps: float = 0.0, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.kind, self.arg = spec.kind, spec.arg
        self.live = spec.kind in ("v4l2", "gst")
        if spec.kind == "gst" and not cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
            raise SourceError("this OpenCV build has no GStreamer support (use v4l2:DEVICE or a video file)")
        if spec.kind == "video" and not Path(spec.arg).is_file():
            raise SourceError(f"video file not found: {spec.arg}")
        self._pacer = _Pacer(0.0 if self.live else fps)
        self._clock = clock
        self._next_warn = -math.inf
        self.retries = 0  # reopen attempts that failed
        self.waiting: str | None = None  # why a live camera gives no frames now ("cannot open", "no frames")
        self._cap = self._open()
        if self._cap is None:
            if not self.live:
                raise SourceError(f"cannot open {spec.kind} source {spec.arg!r}")
            self._away("cannot open")

    def _away(self, why: str) -> None:
        self.waiting = why
        text = f"camera: {self.kind} {self.arg}: {why}; retrying every {self.RETRY_S:g} s"
        now = self._clock()
        if now >= self._next_warn:
            self._next_warn = now + self.WARN_EVERY_S
            log.warning("%s (%d attempts failed so far; next warning in %.0f s at the earliest)", text,
                        self.retries, self.WARN_EVERY_S)  # fmt: skip
        else:
            log.debug("%s", text)

    def _open(self) -> cv2.VideoCapture | None:
        api = {"v4l2": cv2.CAP_V4L2, "gst": cv2.CAP_GSTREAMER}.get(self.kind, cv2.CAP_ANY)
        target: str | int = self.arg
        m = re.fullmatch(r"(?:/dev/video)?(\d+)", self.arg)
        if self.kind == "v4l2" and m:
            target = int(m.group(1))  # OpenCV's V4L2 backend opens by index, not by device name
        # A failed open is reported by us in one line; OpenCV's and FFmpeg's own warnings would add several.
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        try:
            cap = cv2.VideoCapture(target, api)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not cap.isOpened():
            cap.release()
            return None
        if self.kind == "v4l2":
            # One buffered frame: with the driver's default of 4, a slow consumer gets frames ~100 ms old
            # while their stamps (taken when read) look fresh.
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if self.live:
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.READ_TIMEOUT_MS)  # False where the backend lacks it
        return cap

    def frames(self, stop: threading.Event) -> Iterator[Frame | None]:
        while not stop.is_set():
            if self._cap is None:  # a live camera that is away: try again every RETRY_S
                if stop.wait(self.RETRY_S):
                    return
                self._cap = self._open()
                if self._cap is None:
                    self.retries += 1
                    self._away("cannot open")
                yield None
                continue
            if not self._pacer.wait(stop):
                return
            ok, img = self._cap.read()
            mono = time.monotonic_ns()
            if not ok or img is None:
                if not self.live:
                    return  # end of file
                self.bad += 1
                self._cap.release()
                self._cap = None
                self._away("no frames")
                yield None
                continue
            if self.waiting is not None:  # logged on a frame, not on an open: a camera may open and give nothing
                log.info("camera: %s %s delivering frames", self.kind, self.arg)
                self.waiting = None
            t_usec = None if self.live else round(self._cap.get(cv2.CAP_PROP_POS_MSEC) * 1000.0)
            yield Frame(t_usec, mono, _gray(img))

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class DirSource(FrameSource):
    """A directory of images with ``index.csv`` (EuRoC style: ``#timestamp [ns],filename``)."""

    kind = "dir"

    def __init__(self, path: str | Path, fps: float = 0.0) -> None:
        super().__init__()
        self.path = Path(path)
        self.index = read_index(self.path)
        self._pacer = _Pacer(fps)

    def frames(self, stop: threading.Event) -> Iterator[Frame | None]:
        for t_ns, file in self.index:
            if not self._pacer.wait(stop):
                return
            img = cv2.imread(str(file), cv2.IMREAD_GRAYSCALE)
            mono = time.monotonic_ns()
            if img is None:
                self.bad += 1
                continue
            yield Frame(t_ns // 1000, mono, img)


def read_index(path: Path) -> list[tuple[int, Path]]:
    """``PATH/index.csv`` (or EuRoC's ``data.csv``) → [(time_ns, file)]; files are looked up in PATH and PATH/data."""
    if not path.is_dir():
        raise SourceError(f"image directory not found: {path}")
    index = next((path / n for n in ("index.csv", "data.csv") if (path / n).is_file()), None)
    if index is None:
        raise SourceError(f"{path}: no index.csv (rows: time [ns],filename)")
    rows: list[tuple[int, Path]] = []
    with index.open(newline="") as f:
        for lineno, row in enumerate(csv.reader(f), 1):
            if not row or row[0].lstrip().startswith("#"):
                continue
            try:
                t_ns, name = int(row[0]), row[1].strip()
            except (ValueError, IndexError):
                raise SourceError(f"{index}:{lineno}: expected 'time_ns,filename', got {','.join(row)!r}") from None
            file = path / name
            if not file.exists() and (path / "data" / name).exists():
                file = path / "data" / name
            rows.append((t_ns, file))
    if not rows:
        raise SourceError(f"{index}: no frames")
    return rows


class LatestQueue:
    """Bounded queue between a Zenoh callback thread and the main loop: when full, the oldest item is dropped
    (and counted), so the tracker always works on the newest frames."""

    def __init__(self, maxlen: int) -> None:
        self._q: deque[Any] = deque()
        self._maxlen = maxlen
        self._cv = threading.Condition()
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cv:
            if len(self._q) >= self._maxlen:
                self._q.popleft()
                self.dropped += 1
            self._q.append(item)
            self._cv.notify()

    def get(self, timeout: float) -> Any | None:
        with self._cv:
            if not self._q:
                self._cv.wait(timeout)
            return self._q.popleft() if self._q else None


class SimSource(FrameSource):
    """Simulator frames (``CameraImage``) from Zenoh; the callback only enqueues, decoding happens in frames()."""

    kind = "sim"

    def __init__(self, session: Any, key: str, queue_size: int = 2) -> None:
        super().__init__()
        self.queue = LatestQueue(queue_size)
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        # Runs on a Zenoh thread: stamp and enqueue only; never block it with decoding or tracking.
        self.queue.put((sample.payload.to_bytes(), time.monotonic_ns()))

    def frames(self, stop: threading.Event) -> Iterator[Frame | None]:
        while not stop.is_set():
            item = self.queue.get(IDLE_S)
            self.dropped = self.queue.dropped
            if item is None:
                yield None
                continue
            payload, mono = item
            try:
                t_usec, _, img = decode_image(payload)
            except TrackDecodeError:
                self.bad += 1
                continue
            yield Frame(t_usec, mono, _gray(img))

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


def open_source(
    spec: SourceSpec, *, fps: float = 0.0, session: Any = None, key: str = "", queue_size: int = 2
) -> FrameSource:
    """The source for ``spec``; ``session``/``key``/``queue_size`` are for ``sim``. Raises :class:`SourceError`."""
    if spec.kind == "sim":
        return SimSource(session, key, queue_size)
    if spec.kind == "dir":
        return DirSource(spec.arg, fps)
    return CaptureSource(spec, fps)
