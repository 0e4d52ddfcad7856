"""The logs `companion replay` reads, format by format: what kind a file is, its records in order (tlog frames,
DataFlash records, ULog's cut, MCAP records read without an index) and where a damaged one is cut off; and the
result types a replay fills (:class:`ReplayResult`, :class:`Rate`)."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from companion.adapters.mavlink_dialect import mavlink

MCAP_MAGIC = b"\x89MCAP0\r\n"
DATAFLASH_MAGIC = b"\xa3\x95"
ULOG_MAGIC = b"ULog\x01\x12\x35"
MAX_RATE_STEP_S = 60.0  # a longer forward time step is a clock jump (to UNIX time, a reboot), not a sample interval


class ReplayError(Exception):
    """A log that cannot be replayed; the message is one line for the user."""


class Rate:
    """Rate of one input over the whole log, from its own timestamps: sample intervals over their total length.

    Only forward steps of at most :data:`MAX_RATE_STEP_S` count: a repeated stamp is not a new sample, and a step
    backwards (reboot) or a huge one (a clock switching to UNIX time) is not an interval. Gaps in the stream do
    count, so a log with pauses shows its true mean rate."""

    __slots__ = ("first", "intervals", "last", "n", "span_s")

    def __init__(self) -> None:
        self.n = 0
        self.intervals = 0
        self.span_s = 0.0
        self.first = math.nan
        self.last = math.nan

    def add(self, t: float) -> None:
        if self.n == 0:
            self.first = t
        else:
            d = t - self.last
            if 0.0 < d <= MAX_RATE_STEP_S:
                self.intervals += 1
                self.span_s += d
        self.n += 1
        self.last = t

    @property
    def hz(self) -> float:
        return self.intervals / self.span_s if self.span_s > 0 else math.nan


@dataclass
class ReplayResult:
    kind: str
    estimates: list[tuple[float, object]] = field(default_factory=list)
    reference: dict[str, list[tuple[float, float, float, float]]] = field(default_factory=dict)  # name → (t, r, p, y)
    statuses: list = field(default_factory=list)
    inputs: Counter = field(default_factory=Counter)  # messages per type (DataFlash: the whole file's index)
    links: Counter = field(default_factory=Counter)  # MCAP: recorded inputs per link (mavlink, tracks)
    bad: Counter = field(default_factory=Counter)  # undecodable input: unparsable bytes, bad frames
    imu: Rate = field(default_factory=Rate)  # the IMU samples the service takes (configured message and instance)
    gps: Rate = field(default_factory=Rate)  # GPS messages (GPS_RAW_INT; DataFlash GPS), stamped by the receiver
    imu_other_instances: Counter = field(default_factory=Counter)  # the IMU message with another instance id
    imu_blend: tuple[str, ...] = ()  # DataFlash: the IMU instances blended into one sample per instant
    truncated: str | None = None  # where the log is cut off and how much of it was read
    # ArduPilot's AHRS_TRIM_X/Y [rad]: its ATT/AHR2 are of the vehicle body, trimmed from the IMU frame we estimate;
    # added back to the reference so both describe the IMU frame
    reference_trim_rad: tuple[float, float] = (0.0, 0.0)
    wall_s: float = 0.0
    service: object = None

    @property
    def imu_samples(self) -> int:
        return self.imu.n

    @property
    def last_t(self) -> float:
        return self.imu.last


def detect_kind(path: Path) -> str:
    try:
        with path.open("rb") as f:
            head = f.read(8)
    except OSError as e:
        raise ReplayError(f"cannot read {path}: {e.strerror}") from None
    if not head:
        raise ReplayError(f"{path} is empty")
    if head.startswith(MCAP_MAGIC[:5]):
        return "mcap"
    if head.startswith(ULOG_MAGIC[:4]) or path.suffix.lower() == ".ulg":
        return "ulog"
    if head.startswith(DATAFLASH_MAGIC) or path.suffix.lower() == ".bin":
        return "bin"
    if path.suffix.lower() in (".tlog", ".mavlink", ".log"):
        return "tlog"
    raise ReplayError(f"{path}: not a .tlog, DataFlash .bin, PX4 .ulg or MCAP file")


def ulog_cut(data: bytes) -> str | None:
    """Where a ULog's last message runs past the end of the file (every message: size u16, type u8, payload)."""
    pos, n, end = 16, 0, len(data)
    if end < 16:
        return f"truncated in its 16-byte header ({end} bytes)"
    size = 3
    while pos + 3 <= end:
        size = 3 + (data[pos] | data[pos + 1] << 8)
        if pos + size > end:
            break
        pos, n = pos + size, n + 1
    if pos == end:
        return None
    left = f"{end - pos} of its {size} bytes" if end - pos >= 3 else f"in its header, {end - pos} of 3 bytes"
    return (
        f"truncated at byte {pos:,} of {end:,}: its last message is cut off ({left}); the {n:,} messages before it "
        "were replayed"
    )


def raw_frames(messages: list[tuple[str, bytes]], res: ReplayResult) -> list:
    """The ``companion.v1.RawFrame`` records of an MCAP's (topic, data) messages; a damaged one is counted
    (``bad_records``) and skipped."""
    from companion.proto import recording_pb2

    out = []
    for _, data in messages:
        try:
            out.append(recording_pb2.RawFrame.FromString(data))
        except Exception:  # protobuf's DecodeError and friends
            res.bad["bad_records"] += 1
    return out


def add_cut(res: ReplayResult, text: str | None) -> None:
    if text:
        res.truncated = text if res.truncated is None else f"{res.truncated}; {text}"


def tlog_messages(data: bytes, res: ReplayResult, skip: Skip | None = None) -> Iterator[tuple[int, object]]:
    """(offset, message) of a telemetry log: records of an 8-byte big-endian µs timestamp and one MAVLink 1 or 2
    frame, as MAVProxy and QGroundControl write them. Frames are decoded whole (pymavlink's ``decode``, CRC
    checked), four times faster than its byte-wise stream parser; a record that does not decode is counted and
    the reader resynchronises on the next frame start. When the log does not end with a complete record,
    ``res.truncated`` says where it is cut and how much was read. ``skip``: (message ids, callback): a frame with
    one of those ids is not decoded, only CRC-checked (:func:`skippable_frame`), and passed to the callback as
    (message name, source system) instead of being yielded."""
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    i, n = 0, len(data)
    good = 0  # end of the last record that decoded
    skipped = bad_frames = 0  # since that record: counted as undecodable only if a good record follows
    while i + 8 < n:
        j = i + 8
        magic = data[j]
        if magic == 0xFD and j + 3 <= n:
            size = 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        elif magic == 0xFE and j + 2 <= n:
            size = 8 + data[j + 1]
        else:
            skipped += 1
            i += 1
            continue
        if j + size > n:  # runs past the end: the cut-off last record, or a false frame start close to the end
            skipped += 1
            i += 1
            continue
        if skip is not None and (hit := skippable_frame(data, j, size, skip[0])) is not None:
            if skipped or bad_frames:
                res.bad["unparsable_bytes"] += skipped
                res.bad["bad_frames"] += bad_frames
                skipped = bad_frames = 0
            i = good = j + size
            skip[1](*hit)
            continue
        try:
            msg = mav.decode(bytearray(data[j : j + size]))
        except Exception:  # bad CRC or an unknown message: count and resynchronise
            bad_frames += 1
            i += 1
            continue
        if skipped or bad_frames:
            res.bad["unparsable_bytes"] += skipped
            res.bad["bad_frames"] += bad_frames
            skipped = bad_frames = 0
        msg._timestamp = int.from_bytes(data[i : i + 8], "big") * 1e-6  # the record's host time (pymavlink's field)
        i = good = j + size
        yield i, msg
    if good < n:
        add_cut(res, _tlog_cut(data, good, res.inputs.total()))


# Messages the replay itself reads (the autopilot's attitude and the simulator's truth, for the comparison).
REPLAY_REFERENCES = frozenset({"SIMSTATE", "ATTITUDE", "AHRS2"})
Skip = tuple[frozenset[int], Callable[[str, int], None]]


def skipped_ids(keep: frozenset[str]) -> frozenset[int]:
    """The message ids of the dialect whose names are not in ``keep``."""
    return frozenset(i for i, cls in mavlink.mavlink_map.items() if cls.msgname not in keep)


def skippable_frame(data: bytes, j: int, size: int, ids: frozenset[int]) -> tuple[str, int] | None:
    """(name, source system) of the MAVLink frame ``data[j : j + size]`` when its id is in ``ids`` and its CRC
    (pymavlink's, with the message's crc_extra) is right; else None, and the frame goes to pymavlink's decode (an
    id we keep, or a bad frame: decode counts it as it always did). A peek at the header, no unpacking."""
    if data[j] == 0xFD:
        msgid = data[j + 7] | data[j + 8] << 8 | data[j + 9] << 16
        src, end = data[j + 5], j + size - (13 if data[j + 2] & 1 else 0)  # the signature follows the CRC
    else:
        msgid, src, end = data[j + 5], data[j + 3], j + size
    if msgid not in ids:
        return None
    cls = mavlink.mavlink_map[msgid]
    crc = mavlink.x25crc(data[j + 1 : end - 2] + bytes((cls.crc_extra,))).crc
    if crc != data[end - 2] | data[end - 1] << 8:
        return None
    return cls.msgname, src


def _tlog_cut(data: bytes, good: int, n_msgs: int) -> str:
    n = len(data)
    tail, j = n - good, good + 8
    if tail <= 8:
        what = f"its last record is cut off in its timestamp ({tail} of 8 bytes)"
    elif data[j] == 0xFD and j + 3 <= n:
        size = 8 + 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        what = f"its last record is cut off ({tail} of its {size} bytes)"
    elif data[j] == 0xFE and j + 2 <= n:
        what = f"its last record is cut off ({tail} of its {8 + 8 + data[j + 1]} bytes)"
    else:
        what = f"its last {tail:,} bytes are not a MAVLink record"
    return f"truncated at byte {good:,} of {n:,}: {what}; the {n_msgs:,} messages before it were replayed"


def dataflash_cut(conn) -> str | None:
    """Where a DataFlash log is cut, from pymavlink's index: a last record shorter than its format, or a record
    header begun after the last complete one. Padding after the last record (block logs) is not a cut."""
    offsets = getattr(conn, "offsets", None)
    if not offsets or not any(offsets):
        return None
    size = conn.data_len
    ofs, t = max((o[-1], t) for t, o in enumerate(offsets) if o)
    fmt = conn.formats.get(t)
    if fmt is None:
        return None
    n = sum(conn.counts)
    end = ofs + fmt.len
    if end > size:
        name = conn.id_to_name.get(t, f"type {t}")
        return (f"truncated at byte {ofs:,} of {size:,}: its last record ({name}, {fmt.len} bytes) has only "
                f"{size - ofs} of them; the {n - 1:,} records before it were read")  # fmt: skip
    rest = bytes(conn.data_map[end:size]) if size - end <= 3 else b""
    if rest and DATAFLASH_MAGIC.startswith(rest[:2]):
        return (f"truncated at byte {end:,} of {size:,}: a record begins there with {len(rest)} of its "
                f"3 header bytes; the {n:,} records before it were read")  # fmt: skip
    return None


def dataflash_messages(conn, res: ReplayResult, types: list[str] | None = None):
    """pymavlink's messages of a log until its end; a record it cannot parse ends the replay and is reported."""
    while True:
        try:
            msg = conn.recv_match(type=types)
        except Exception as e:  # pymavlink raises assorted errors on a damaged record
            where = getattr(conn, "offset", None)
            at = f" at byte {where:,} of {conn.data_len:,}" if where is not None else ""
            add_cut(res, f"unreadable record{at} ({type(e).__name__}); the records before it were replayed")
            return
        if msg is None:
            return
        yield msg


@dataclass
class McapRead:
    metadata: dict[str, str]  # the "companion" metadata record
    messages: list[tuple[str, bytes]]  # (topic, data) of the topics asked for, in file order
    truncated: str | None


class _CountingReader:
    def __init__(self, f) -> None:
        self.f = f
        self.n = 0

    def read(self, k: int = -1) -> bytes:
        b = self.f.read(k)
        self.n += len(b)
        return b


def read_mcap(path: Path, topics: tuple[str, ...]) -> McapRead:
    """An MCAP file record by record (no summary or index needed): a recording whose writer was killed reads up
    to its last complete chunk, and ``truncated`` says where it stops. Unreadable from the start: ReplayError."""
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    out = McapRead({}, [], None)
    channels: dict[int, str] = {}
    records = messages = good = 0
    footer = False
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            cr = _CountingReader(f)
            try:
                for rec in StreamReader(cr).records:
                    good = cr.n
                    records += 1
                    if isinstance(rec, Message):
                        messages += 1
                        topic = channels.get(rec.channel_id)
                        if topic is not None:
                            out.messages.append((topic, rec.data))
                    elif isinstance(rec, Channel):
                        if rec.topic in topics:
                            channels[rec.id] = rec.topic
                    elif isinstance(rec, Metadata):
                        if rec.name == "companion":
                            out.metadata.update(rec.metadata)
                    elif isinstance(rec, Footer):
                        footer = True
            except Exception as e:  # mcap's EndOfFile, InvalidMagic, RecordLengthLimitExceeded, struct errors, ...
                if records == 0:
                    raise ReplayError(f"{path}: unreadable MCAP ({type(e).__name__} at byte {cr.n:,} of {size:,}); "
                                      "not one record could be read") from None  # fmt: skip
    except OSError as e:
        raise ReplayError(f"{path}: cannot read: {e.strerror}") from None
    if not footer:
        out.truncated = (
            f"truncated at byte {good:,} of {size:,}: no footer (its writer did not close it) and the last "
            f"{size - good:,} bytes are an incomplete record; the {messages:,} messages before it were read "
            "(`companion recover` makes it a valid MCAP for other tools)"
        )
    return out


def timed_tracks(payloads: list[bytes]) -> list[tuple[float, bytes]]:
    """(frame time, payload) sorted by time; undecodable payloads keep their place at time 0 (and get counted)."""
    from companion.adapters.tracks_codec import TrackDecodeError, decode_tracks

    out = []
    for p in payloads:
        try:
            out.append((decode_tracks(p).time_s, p))
        except TrackDecodeError:
            out.append((0.0, p))
    return sorted(out, key=lambda x: x[0])
