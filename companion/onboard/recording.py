"""Flight recording to MCAP (foxglove-sdk): every input as received, every output, aid-source status records,
health snapshots and log lines — self-describing, rotated by size and time, pruned to a disk budget.

Inputs are stored byte for byte with a global sequence number (``companion.v1.RawFrame``), so replay feeds the
service exactly what it handled, in the same order (ArduPilot EKF3's data-abstraction idea: record at the
boundary); beside them the MAVLink is written decoded, one JSON-schema channel per message type
(``/mavlink/in/RAW_IMU``, ``/mavlink/out/ATTITUDE``, ...) for plotting. Estimates use Foxglove's well-known schemas
(LocationFix, PoseInFrame, and FrameTransform enu → ned → base_link) and ``/estimate`` with their σ; log lines use
Log. The writer is flushed often enough (checked each service loop tick, 50 ms) that
nothing older than ``flush_interval_s`` is lost when the process is killed.

A write error (a full disk, a failing SD card) never reaches the service: the recorder stops, counts it, queues one
announcement in ``events`` (the service sends it as STATUSTEXT) and reports it in :meth:`Recorder.state`; it
reopens a new file with back-off once the disk has room again. Navigation and outputs go on meanwhile.

The same channels can be served live on a local Foxglove WebSocket (``foxglove_port``), with or without files
(``files = false``: the live view alone, e.g. ``companion run --no-record --foxglove``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import threading
import time
import weakref
from collections import deque
from pathlib import Path

import foxglove
from foxglove.channels import FrameTransformChannel, LocationFixChannel, LogChannel, PoseInFrameChannel
from foxglove.mcap import MCAPWriteOptions
from foxglove.messages import Log, Timestamp

from companion.adapters import mavlink_json
from companion.adapters.mavlink_dialect import mavlink
from companion.onboard.config import RecordingConfig
from companion.onboard.recording_channels import (
    ESTIMATE_SCHEMA,
    HEALTH_SCHEMA,
    RAW_SCHEMA,
    STATUS_SCHEMA,
    TOPIC_CONTROL_IN,
    TOPIC_ESTIMATE,
    TOPIC_MAVLINK_DECODED,
    TOPIC_MAVLINK_IN,
    TOPIC_MAVLINK_OUT,
    TOPIC_TF,
    TOPIC_TRACKS_IN,
    TRACKS_SCHEMA,
    estimate_json,
    location_fix,
    log_level,
    pose_messages,
    sensor_timestamp,
    status_record,
)
from companion.proto import recording_pb2

log = logging.getLogger("companion.onboard.recording")

# The service loop calls tick() every 50 ms: flushing this much early keeps every message older than
# flush_interval_s on disk even when a tick comes late.
FLUSH_MARGIN_S = 0.1
CHUNK_BYTES = 256 * 1024
# After a write error: the first reopen after RETRY_FIRST_S, each failure doubling the wait up to RETRY_MAX_S (reset
# once a file has been written for RETRY_MAX_S), and none while the disk has less than RESUME_FREE_BYTES free.
RETRY_FIRST_S = 2.0
RETRY_MAX_S = 60.0
RESUME_FREE_BYTES = 2**20


class _SinkErrors(logging.Filter):
    """foxglove logs one warning per message a failed MCAP writer refuses (thousands a second) and raises nothing:
    the first is let through, the rest are dropped, and every live recorder is told, so its next tick checks its
    writer at once (a flush raises on the one that failed) instead of at the next flush."""

    PREFIX = "error logging message"

    def __init__(self) -> None:
        super().__init__()
        self.recorders: weakref.WeakSet[Recorder] = weakref.WeakSet()

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if not text.startswith(self.PREFIX):
            return True
        recorders = list(self.recorders)
        first = not recorders  # a sink of someone else's
        for r in recorders:
            first |= not r._sink_error
            r._sink_error = True
            r._sink_error_text = r._sink_error_text or text[len(self.PREFIX) :].strip(": ")
            r.dropped_messages += 1
        return first


_SINK_ERRORS = _SinkErrors()
logging.getLogger("foxglove.log_sink_set").addFilter(_SINK_ERRORS)


class Recorder:
    """Owns the MCAP sink(s) of one foxglove Context; channels are created once and survive rotation.

    ``retry``: reopen after a write error (the daemon); off, the first error ends the recording (a replay's
    ``--out``, which must be the whole run or nothing)."""

    def __init__(self, cfg: RecordingConfig, config_json: str = "{}", retry: bool = True) -> None:
        self.cfg = cfg
        self.retry = retry
        self.write_errors = 0  # the writer failed (flush, rotation, close) or a file could not be started
        self.unrecorded_frames = 0  # RawFrames (inputs and outputs) that went to no file: recording was stopped
        self.dropped_messages = 0  # messages the failing writer refused before its failure was noticed
        self.last_error = ""
        self.events: deque[tuple[int, str]] = deque(maxlen=8)  # (logging level, STATUSTEXT text) to announce
        self._stopped = False  # files wanted, none open because of a write error
        self._announced = False  # this stop was announced (once, until recording resumes)
        self._retry_at = math.inf
        self._backoff_s = RETRY_FIRST_S
        self._sink_error = False
        self._sink_error_text = ""
        self.dir = Path(cfg.directory)
        if cfg.files:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.ctx = foxglove.Context()
        self._config_json = config_json
        self.seq = 0
        self.counts: dict[str, int] = {}
        c = self.ctx
        self.ch_in = foxglove.Channel(TOPIC_MAVLINK_IN, schema=RAW_SCHEMA, message_encoding="protobuf", context=c)
        self.ch_tracks = foxglove.Channel(TOPIC_TRACKS_IN, schema=RAW_SCHEMA, message_encoding="protobuf", context=c)
        self.ch_out = foxglove.Channel(TOPIC_MAVLINK_OUT, schema=RAW_SCHEMA, message_encoding="protobuf", context=c)
        self.ch_control = foxglove.Channel(
            TOPIC_CONTROL_IN, schema=RAW_SCHEMA, message_encoding="protobuf", context=c
        )
        self.ch_tracks_decoded = foxglove.Channel(
            "/camera/tracks", schema=TRACKS_SCHEMA, message_encoding="protobuf", context=c
        )
        self.ch_status: dict[str, foxglove.Channel] = {}
        self.ch_health = foxglove.Channel("/health", schema=HEALTH_SCHEMA, context=c)
        self.ch_fix = LocationFixChannel("/estimate/location", context=c)
        self.ch_pose = PoseInFrameChannel("/estimate/pose_ned", context=c)
        self.ch_tf = FrameTransformChannel(TOPIC_TF, context=c)
        self.ch_log = LogChannel("/log", context=c)
        self.ch_estimate = foxglove.Channel(TOPIC_ESTIMATE, schema=ESTIMATE_SCHEMA, context=c)
        self.ch_decoded: dict[tuple[str, str], foxglove.Channel] = {}
        self.decode_errors = 0  # frames recorded raw whose decoded copy could not be written
        self._writer = None
        self._path: Path | None = None
        self._opened_mono = 0.0
        self._last_flush = 0.0
        self._server = None
        if cfg.foxglove_port > 0:
            try:
                self._server = foxglove.start_server(
                    name="companion", host="127.0.0.1", port=cfg.foxglove_port, context=c
                )
            except RuntimeError as e:  # FoxgloveError: e.g. the port is in use
                # strerror carries the text: callers report OSError as "...: {e.strerror}"
                raise OSError(errno.EADDRINUSE, f"Foxglove WebSocket on 127.0.0.1:{cfg.foxglove_port}: {e}") from None
            log.info("live Foxglove view on ws://127.0.0.1:%d", self._server.port)
        if cfg.files:
            _SINK_ERRORS.recorders.add(self)
            self._open(start=True)

    @property
    def server_port(self) -> int | None:
        """The live Foxglove WebSocket's port, or None when it is off."""
        return self._server.port if self._server is not None else None

    @property
    def path(self) -> Path | None:
        return self._path

    # -- files -------------------------------------------------------------------------------------------
    def _open(self, start: bool = False) -> None:
        """A new file; on a write error the recorder stops (see :meth:`_fail`). At start a file that cannot be
        created at all (no such directory, no permission) raises OSError: that is a configuration error."""
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        path = self.dir / f"companion-{stamp}-{time.monotonic_ns() % 1_000_000:06d}.mcap"
        opts = MCAPWriteOptions(chunk_size=CHUNK_BYTES)
        try:
            writer = foxglove.open_mcap(str(path), context=self.ctx, writer_options=opts)
        except OSError as e:
            if start:
                raise
            self._fail(f"{path}: {e}")
            return
        try:
            writer.write_metadata("companion", {"config": self._config_json, "schema_version": "1"})
            writer.flush()  # header and configuration on disk now: a full disk shows here, not a second later
        except Exception as e:  # FoxgloveError (a RuntimeError): the disk is full or failing
            with contextlib.suppress(Exception):  # closed, or its drop at exit logs from a dead interpreter
                writer.close()
            path.unlink(missing_ok=True)  # a header at most
            self._fail(f"{path}: {e}")
            return
        self._writer = writer
        self._path = path
        self._opened_mono = time.monotonic()
        self._last_flush = self._opened_mono
        self._sink_error, self._sink_error_text = False, ""
        if self._stopped:
            self._stopped = self._announced = False
            self.events.append((logging.INFO, "recording resumed"))
            log.info("recording resumed to %s after %d write errors", path, self.write_errors)
        else:
            log.info("recording to %s", path)
        self._prune()

    def _free_bytes(self) -> int | None:
        try:
            st = os.statvfs(self.dir)
        except OSError:
            return None
        return st.f_bavail * st.f_frsize

    def _fail(self, why: str) -> None:
        """Count a write error and stop recording; announce it once (until recording resumes); schedule a
        reopen when retrying."""
        self.write_errors += 1
        self.last_error = why
        self._stopped = True
        self._retry_at = time.monotonic() + self._backoff_s if self.retry else math.inf
        retry = f"next try in {self._backoff_s:.0f} s" if self.retry else "not retried"
        self._backoff_s = min(2 * self._backoff_s, RETRY_MAX_S)
        if self._announced:
            log.debug("recording still stopped (%s); %s", why, retry)
            return
        self._announced = True
        free = self._free_bytes()
        full = free is not None and free < CHUNK_BYTES
        self.events.append((logging.WARNING, f"recording stopped: {'disk full' if full else 'write error'}"))
        left = "" if free is None else f"; {free / 1024:.0f} KiB free"
        log.warning("recording stopped: %s%s; navigation and outputs go on; %s", why, left, retry)

    def _stop(self, why: str) -> None:
        """The open writer failed: close it (it cannot write any more) and stop."""
        w, self._writer = self._writer, None
        if w is not None:
            with contextlib.suppress(Exception):  # it fails again; closing detaches it from the channels
                w.close()
        self._fail(f"{self._path}: {why}")

    def _prune(self) -> None:
        files = sorted(self.dir.glob("companion-*.mcap"), key=lambda p: (p.stat().st_mtime_ns, p.name))
        total = sum(p.stat().st_size for p in files)
        budget = self.cfg.budget_mb * 2**20
        for p in files:
            if total <= budget or p == self._path:
                break
            total -= p.stat().st_size
            p.unlink(missing_ok=True)
            log.info("pruned %s (disk budget %.0f MiB)", p, self.cfg.budget_mb)

    def tick(self) -> None:
        """Flush, rotate and prune as due, and reopen after a write error; call from the service loop about
        every 50 ms. Never raises."""
        now = time.monotonic()
        if self._writer is None:
            if self._stopped and now >= self._retry_at:
                free = self._free_bytes()
                if free is not None and free < RESUME_FREE_BYTES:  # still full: not even a new, empty file
                    self._retry_at = now + self._backoff_s
                    self._backoff_s = min(2 * self._backoff_s, RETRY_MAX_S)
                else:
                    self._open()
            return
        if self._sink_error or now - self._last_flush >= self.cfg.flush_interval_s - FLUSH_MARGIN_S:
            try:
                self._writer.flush()
                size = self._path.stat().st_size if self._path and self._path.exists() else 0
            except Exception as e:  # FoxgloveError, or OSError from a failing disk
                self._stop(self._sink_error_text or str(e))
                return
            self._sink_error = False  # another recorder's writer failed, not ours
            self._last_flush = now
            if now - self._opened_mono >= RETRY_MAX_S:
                self._backoff_s = RETRY_FIRST_S  # written for a while: the next error starts the back-off afresh
            if size >= self.cfg.max_file_mb * 2**20 or now - self._opened_mono >= self.cfg.max_file_s:
                w, self._writer = self._writer, None
                try:
                    w.close()
                except Exception as e:
                    self._writer = w
                    self._stop(str(e))
                    return
                self._open()

    def close(self) -> None:
        """Close the file and the live view; a write error here is counted and logged, not raised."""
        self.retry = False
        _SINK_ERRORS.recorders.discard(self)
        if self._writer is not None:
            w, self._writer = self._writer, None
            try:
                w.close()
            except Exception as e:
                self._fail(f"{self._path}: {e}")
        if self._server is not None:
            self._server.stop()
            self._server = None

    def state(self) -> dict:
        """For the service's health: recording or stopped by a write error, and what was lost."""
        return {
            "state": "stopped" if self._stopped else "recording" if self._writer is not None else "off",
            "file": None if self._path is None else str(self._path),
            "write_errors": self.write_errors,
            "unrecorded_frames": self.unrecorded_frames,
            "dropped_messages": self.dropped_messages,
            "decode_errors": self.decode_errors,
            "last_error": self.last_error,
        }

    # -- records -----------------------------------------------------------------------------------------
    def _raw(self, channel, link: str, data: bytes, recv_mono_ns: int | None = None) -> None:
        self.seq += 1
        mono = time.monotonic_ns() if recv_mono_ns is None else recv_mono_ns
        m = recording_pb2.RawFrame(seq=self.seq, recv_mono_ns=mono, link=link, data=data)
        channel.log(m.SerializeToString(), log_time=time.time_ns())
        self.counts[link] = self.counts.get(link, 0) + 1
        if self._stopped:
            self.unrecorded_frames += 1

    def mavlink_in(self, data: bytes, recv_mono_ns: int | None = None, msg=None) -> None:
        """A received MAVLink frame; ``recv_mono_ns``: the host time the service's decisions used for it; ``msg``:
        the frame parsed already (else it is parsed here) for its decoded channel."""
        self._raw(self.ch_in, "mavlink", data, recv_mono_ns)
        self._decoded("in", data, msg)

    def _decoded(self, direction: str, data: bytes, msg) -> None:
        """The frame's fields on /mavlink/<direction>/<TYPE>: every type we send, the received types that matter
        (mavlink_json.DECODED_IN). A failure here is counted, never raised: the raw frame is recorded already."""
        try:
            msgs = [msg] if msg is not None else mavlink.MAVLink(None).parse_buffer(data) or []
            for m in msgs:
                mtype = m.get_type()
                if mtype == "BAD_DATA" or (direction == "in" and mtype not in mavlink_json.DECODED_IN):
                    continue
                ch = self.ch_decoded.get((direction, mtype))
                if ch is None:
                    sch = mavlink_json.schema(mtype)
                    if sch is None:
                        continue
                    ch = foxglove.Channel(f"{TOPIC_MAVLINK_DECODED[direction]}/{mtype}", schema=sch, context=self.ctx)
                    self.ch_decoded[(direction, mtype)] = ch
                ch.log(mavlink_json.to_json(m, self.seq), log_time=time.time_ns())
        except Exception:  # a frame pymavlink cannot take apart: the raw copy is the record
            self.decode_errors += 1

    def control_in(self, event: dict) -> None:
        """A parameter change or command the service carries out (see TOPIC_CONTROL_IN)."""
        self._raw(self.ch_control, "control", json.dumps(event, sort_keys=True).encode())

    def tracks_in(self, payload: bytes) -> None:
        self._raw(self.ch_tracks, "tracks", payload)
        self.ch_tracks_decoded.log(payload, log_time=time.time_ns())

    def mavlink_out(self, data: bytes, msg=None) -> None:
        self._raw(self.ch_out, "mavlink_out", data)
        self._decoded("out", data, msg)

    def status(self, s) -> None:
        ch = self.ch_status.get(s.source)
        if ch is None:
            ch = foxglove.Channel(f"/aid/{s.source}", schema=STATUS_SCHEMA, context=self.ctx)
            self.ch_status[s.source] = ch
        ch.log(status_record(s), log_time=time.time_ns())

    def health(self, h: dict) -> None:
        self.ch_health.log(json.loads(json.dumps(h, default=str)), log_time=time.time_ns())

    def estimate(self, t_s: float, est, ned) -> None:
        ts = sensor_timestamp(t_s)
        self.ch_estimate.log(estimate_json(t_s, est, ned), log_time=time.time_ns())
        self.ch_fix.log(location_fix(ts, est), log_time=time.time_ns())
        if ned is not None:
            pose, tfs = pose_messages(ts, est, ned)
            self.ch_pose.log(pose, log_time=time.time_ns())
            for tf in tfs:
                self.ch_tf.log(tf, log_time=time.time_ns())

    def log_line(self, level: int, name: str, text: str) -> None:
        now = time.time_ns()
        self.ch_log.log(
            Log(timestamp=Timestamp(now // 1_000_000_000, now % 1_000_000_000), level=log_level(level), message=text,
                name=name),
            log_time=now,
        )  # fmt: skip


class RecorderLogHandler(logging.Handler):
    """Log lines into the recording too, except foxglove's own: a failing writer logs a warning for each message
    it refuses, and writing that warning into it again recursed until the stack overflowed (SIGSEGV)."""

    def __init__(self, rec: Recorder) -> None:
        super().__init__(logging.INFO)
        self.rec = rec
        self._inside = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.startswith("foxglove") or getattr(self._inside, "busy", False):
            return
        self._inside.busy = True
        try:
            with contextlib.suppress(Exception):  # a logging handler must never raise
                self.rec.log_line(record.levelno, record.name, record.getMessage())
        finally:
            self._inside.busy = False
