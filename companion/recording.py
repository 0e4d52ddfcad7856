"""Flight recording to MCAP (foxglove-sdk): every input as received, every output, aid-source status records,
health snapshots and log lines — self-describing, rotated by size and time, pruned to a disk budget.

Inputs are stored byte for byte with a global sequence number (``companion.v1.RawFrame``), so replay feeds the
service exactly what it handled, in the same order (ArduPilot EKF3's data-abstraction idea: record at the
boundary). Estimates use Foxglove's well-known schemas (LocationFix, PoseInFrame); log lines use Log.
The writer is flushed every ``flush_interval_s`` (checked each service loop tick, 50 ms), so a killed process
loses about that much.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import foxglove
from foxglove import Schema
from foxglove.channels import LocationFixChannel, LogChannel, PoseInFrameChannel
from foxglove.mcap import MCAPWriteOptions
from foxglove.messages import LocationFix, Log, LogLevel, Pose, PoseInFrame, Quaternion, Timestamp, Vector3
from google.protobuf import descriptor_pb2

from companion.nav.rotation import dcm_to_quat
from companion.proto import recording_pb2, tracks_pb2

log = logging.getLogger("companion.recording")

TOPIC_MAVLINK_IN = "/mavlink/in"
TOPIC_TRACKS_IN = "/tracks/in"
TOPIC_MAVLINK_OUT = "/mavlink/out"


def _fds(file_descriptor) -> bytes:
    fds = descriptor_pb2.FileDescriptorSet()
    file_descriptor.CopyToProto(fds.file.add())
    return fds.SerializeToString()


RAW_SCHEMA = Schema(name="companion.v1.RawFrame", encoding="protobuf", data=_fds(recording_pb2.DESCRIPTOR))
TRACKS_SCHEMA = Schema(name="companion.v1.FeatureTracks", encoding="protobuf", data=_fds(tracks_pb2.DESCRIPTOR))
STATUS_SCHEMA = {
    "type": "object",
    "title": "companion.AidStatus",
    "properties": {
        "source": {"type": "string"},
        "time_s": {"type": "number", "description": "sensor time of the measurement [s]"},
        "fused": {"type": "boolean"},
        "reason": {"type": "string"},
        "innovation": {"type": "array", "items": {"type": "number"}},
        "innovation_var": {"type": "array", "items": {"type": "number"}},
        "nis": {"type": "number"},
        "test_ratio": {"type": "number"},
    },
}
HEALTH_SCHEMA = {"type": "object", "title": "companion.Health"}


@dataclass
class RecordingConfig:
    enabled: bool = True
    directory: str = "recordings"  # relative to the working directory (systemd: the StateDirectory)
    max_file_mb: float = 256.0  # rotate when a file reaches this size [MiB]
    max_file_s: float = 600.0  # ... or this age [s]
    budget_mb: float = 2048.0  # delete the oldest recordings beyond this total [MiB]
    flush_interval_s: float = 1.0  # crash safety: at most this much is lost on SIGKILL [s]
    foxglove_port: int = 0  # > 0: serve the same channels on a local Foxglove WebSocket (127.0.0.1)


class Recorder:
    """Owns the MCAP sink(s) of one foxglove Context; channels are created once and survive rotation."""

    def __init__(self, cfg: RecordingConfig, config_json: str = "{}") -> None:
        self.cfg = cfg
        self.dir = Path(cfg.directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.ctx = foxglove.Context()
        self._config_json = config_json
        self.seq = 0
        self.counts: dict[str, int] = {}
        c = self.ctx
        self.ch_in = foxglove.Channel(TOPIC_MAVLINK_IN, schema=RAW_SCHEMA, message_encoding="protobuf", context=c)
        self.ch_tracks = foxglove.Channel(TOPIC_TRACKS_IN, schema=RAW_SCHEMA, message_encoding="protobuf", context=c)
        self.ch_out = foxglove.Channel(TOPIC_MAVLINK_OUT, schema=RAW_SCHEMA, message_encoding="protobuf", context=c)
        self.ch_tracks_decoded = foxglove.Channel(
            "/camera/tracks", schema=TRACKS_SCHEMA, message_encoding="protobuf", context=c
        )
        self.ch_status: dict[str, foxglove.Channel] = {}
        self.ch_health = foxglove.Channel("/health", schema=HEALTH_SCHEMA, context=c)
        self.ch_fix = LocationFixChannel("/estimate/location", context=c)
        self.ch_pose = PoseInFrameChannel("/estimate/pose_ned", context=c)
        self.ch_log = LogChannel("/log", context=c)
        self._writer = None
        self._path: Path | None = None
        self._opened_mono = 0.0
        self._last_flush = 0.0
        self._server = None
        if cfg.foxglove_port > 0:
            self._server = foxglove.start_server(name="companion", host="127.0.0.1", port=cfg.foxglove_port, context=c)
        self._open()

    @property
    def path(self) -> Path | None:
        return self._path

    # -- files -------------------------------------------------------------------------------------------
    def _open(self) -> None:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        path = self.dir / f"companion-{stamp}-{time.monotonic_ns() % 1_000_000:06d}.mcap"
        opts = MCAPWriteOptions(chunk_size=256 * 1024)
        self._writer = foxglove.open_mcap(str(path), context=self.ctx, writer_options=opts)
        self._writer.write_metadata("companion", {"config": self._config_json, "schema_version": "1"})
        self._path = path
        self._opened_mono = time.monotonic()
        self._last_flush = self._opened_mono
        log.info("recording to %s", path)
        self._prune()

    def _prune(self) -> None:
        files = sorted(self.dir.glob("companion-*.mcap"), key=lambda p: p.stat().st_mtime)
        total = sum(p.stat().st_size for p in files)
        budget = self.cfg.budget_mb * 2**20
        for p in files:
            if total <= budget or p == self._path:
                break
            total -= p.stat().st_size
            p.unlink(missing_ok=True)
            log.info("pruned %s (disk budget %.0f MiB)", p, self.cfg.budget_mb)

    def tick(self) -> None:
        """Flush, rotate and prune as due; call from the service loop about every 50 ms."""
        if self._writer is None:
            return
        now = time.monotonic()
        if now - self._last_flush >= self.cfg.flush_interval_s:
            self._writer.flush()
            self._last_flush = now
            size = self._path.stat().st_size if self._path and self._path.exists() else 0
            if size >= self.cfg.max_file_mb * 2**20 or now - self._opened_mono >= self.cfg.max_file_s:
                self._writer.close()
                self._open()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    # -- records -----------------------------------------------------------------------------------------
    def _raw(self, channel, link: str, data: bytes) -> None:
        self.seq += 1
        m = recording_pb2.RawFrame(seq=self.seq, recv_mono_ns=time.monotonic_ns(), link=link, data=data)
        channel.log(m.SerializeToString(), log_time=time.time_ns())
        self.counts[link] = self.counts.get(link, 0) + 1

    def mavlink_in(self, data: bytes) -> None:
        self._raw(self.ch_in, "mavlink", data)

    def tracks_in(self, payload: bytes) -> None:
        self._raw(self.ch_tracks, "tracks", payload)
        self.ch_tracks_decoded.log(payload, log_time=time.time_ns())

    def mavlink_out(self, data: bytes) -> None:
        self._raw(self.ch_out, "mavlink_out", data)

    def status(self, s) -> None:
        ch = self.ch_status.get(s.source)
        if ch is None:
            ch = foxglove.Channel(f"/aid/{s.source}", schema=STATUS_SCHEMA, context=self.ctx)
            self.ch_status[s.source] = ch

        def fin(x: float) -> float | None:
            return float(x) if x == x and abs(x) != float("inf") else None

        ch.log(
            {
                "source": s.source,
                "time_s": s.time_s,
                "fused": s.fused,
                "reason": s.reason,
                "innovation": [fin(v) for v in s.innovation.tolist()],
                "innovation_var": [fin(v) for v in s.innovation_var.tolist()],
                "nis": fin(s.nis),
                "test_ratio": fin(s.test_ratio),
            },
            log_time=time.time_ns(),
        )

    def health(self, h: dict) -> None:
        self.ch_health.log(json.loads(json.dumps(h, default=str)), log_time=time.time_ns())

    def estimate(self, t_s: float, est, ned) -> None:
        ts = Timestamp(int(t_s), round((t_s % 1.0) * 1e9) % 1_000_000_000)

        sp = est.sd_pos_n_m**2
        self.ch_fix.log(
            LocationFix(
                timestamp=ts,
                frame_id="wgs84",
                latitude=math.degrees(est.lat_rad),
                longitude=math.degrees(est.lon_rad),
                altitude=est.alt_m,
                position_covariance=[sp[1], 0, 0, 0, sp[0], 0, 0, 0, sp[2]],  # ENU order
            ),
            log_time=time.time_ns(),
        )
        if ned is not None:
            w, x, y, z = dcm_to_quat(est.C_b_n).tolist()
            self.ch_pose.log(
                PoseInFrame(
                    timestamp=ts,
                    frame_id="ned",
                    pose=Pose(
                        position=Vector3(x=ned[0], y=ned[1], z=ned[2]), orientation=Quaternion(x=x, y=y, z=z, w=w)
                    ),
                ),
                log_time=time.time_ns(),
            )

    def log_line(self, level: int, name: str, text: str) -> None:
        lv = (
            LogLevel.Error
            if level >= logging.ERROR
            else LogLevel.Warning
            if level >= logging.WARNING
            else LogLevel.Info
        )
        now = time.time_ns()
        self.ch_log.log(
            Log(timestamp=Timestamp(now // 1_000_000_000, now % 1_000_000_000), level=lv, message=text, name=name),
            log_time=now,
        )


class RecorderLogHandler(logging.Handler):
    """Log lines into the recording too."""

    def __init__(self, rec: Recorder) -> None:
        super().__init__(logging.INFO)
        self.rec = rec

    def emit(self, record: logging.LogRecord) -> None:
        with contextlib.suppress(Exception):  # a logging handler must never raise
            self.rec.log_line(record.levelno, record.name, record.getMessage())
