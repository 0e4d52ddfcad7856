"""MAVLink 2 signing of raw frames, for a router that must not re-encode what it forwards.

pymavlink signs only the messages it packs itself and verifies inside its parser. A router forwards frames as
received (system, component, sequence and any signature kept), so signing here works on the raw bytes: a frame
without a signature gets the signed flag, its CRC recomputed over the new header, and the 13-byte signature block
(link id, 48-bit timestamp in 10 µs since 2015-01-01, first 6 bytes of SHA-256(key + frame)) appended, exactly as
pymavlink's ``sign_packet``; frames already signed pass unchanged.

Verification is ours too: pymavlink records a stream's timestamp before it checks the signature, so one forged
frame with a future timestamp would lock out every genuine frame of that stream. Here a timestamp is recorded only
once the signature is good.
"""

from __future__ import annotations

import hashlib
import stat
import struct
import time
from collections.abc import Iterable
from pathlib import Path

from companion.adapters.mavlink_dialect import mavlink

EPOCH_2015_S = 1420070400
SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13: link id, 6-byte timestamp, 6-byte signature
IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
NEW_STREAM_TOLERANCE = 6000 * 1000  # a new stream may start up to one minute behind our timestamp [10 µs]


def load_key(path: str | Path) -> bytes:
    """The 32-byte secret key from ``path``: 32 raw bytes, or 64 hexadecimal digits (surrounding whitespace
    ignored). Raises ``ValueError`` with one line."""
    p = Path(path)
    try:
        data = p.read_bytes()
        mode = p.stat().st_mode
    except OSError as e:
        raise ValueError(f"cannot read signing key {str(p)!r}: {e.strerror}") from None
    if len(data) == 32:
        key = data
    else:
        text = data.decode("ascii", errors="replace").strip()
        if len(text) != 64:
            raise ValueError(f"signing key {str(p)!r} must be 32 raw bytes or 64 hex digits (got {len(data)} bytes)")
        try:
            key = bytes.fromhex(text)
        except ValueError:
            raise ValueError(f"signing key {str(p)!r}: 64 characters but not hexadecimal") from None
    if key == bytes(32):
        raise ValueError(f"signing key {str(p)!r} is all zeros (MAVLink's 'signing off')")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        import logging

        logging.getLogger("companion").warning("signing key %s is readable by others (chmod 600 it)", p)
    return key


def timestamp_now() -> int:
    """MAVLink signing time: 10 µs units since 2015-01-01 UTC (the signing spec's clock, not sensor time)."""
    return int((max(time.time(), EPOCH_2015_S) - EPOCH_2015_S) * 100_000)


def message_ids(names: Iterable[str]) -> frozenset[int]:
    by_name = {c.msgname: i for i, c in mavlink.mavlink_map.items()}
    return frozenset(by_name[n] for n in names)


class LinkSigning:
    """Signing state of one link: its key, link id and outgoing timestamp, and the incoming streams' timestamps.

    ``state`` may be a pymavlink ``MAVLinkSigning`` (the autopilot link, whose own messages pymavlink signs): then
    the timestamp is shared, so pymavlink's and our signatures never reuse one."""

    def __init__(self, key: bytes, link_id: int, allow_unsigned: frozenset[int] = frozenset(), state=None) -> None:
        if state is None:
            state = mavlink.MAVLinkSigning()
            state.secret_key = key
            state.link_id = link_id
            state.timestamp = timestamp_now()
        self.state = state
        self.key = key
        self.allow_unsigned = allow_unsigned
        self._streams: dict[tuple[int, int, int], int] = {}

    def _next_timestamp(self) -> int:
        s = self.state
        s.timestamp = max(s.timestamp + 1, timestamp_now())
        return s.timestamp

    def sign(self, frame: bytes | bytearray) -> bytes | None:
        """``frame`` with a signature: unchanged when it has one, None for what cannot be signed (MAVLink 1, an
        unknown message id whose CRC extra we do not know, a malformed frame)."""
        if len(frame) < 12 or frame[0] != mavlink.PROTOCOL_MARKER_V2:
            return None
        if frame[2] & IFLAG_SIGNED:
            return bytes(frame)
        plen = frame[1]
        if len(frame) != 10 + plen + 2:
            return None
        cls = mavlink.mavlink_map.get(frame[7] | frame[8] << 8 | frame[9] << 16)
        if cls is None:
            return None
        out = bytearray(frame[: 10 + plen])
        out[2] |= IFLAG_SIGNED
        crc = mavlink.x25crc(out[1:])
        crc.accumulate(struct.pack("B", cls.crc_extra))
        out += struct.pack("<H", crc.crc)
        out += struct.pack("<BQ", self.state.link_id, self._next_timestamp())[:7]
        out += hashlib.sha256(self.key + out).digest()[:6]
        return bytes(out)

    def check(self, msg) -> str:
        """Classify a parsed frame: "signed" (good), "unsigned_allowed", "unsigned", "bad_signature", "replayed"."""
        buf = msg.get_msgbuf()
        signed = len(buf) > SIGNATURE_LEN and buf[0] == mavlink.PROTOCOL_MARKER_V2 and buf[2] & IFLAG_SIGNED
        if not signed:
            return "unsigned_allowed" if msg.get_msgId() in self.allow_unsigned else "unsigned"
        if hashlib.sha256(self.key + bytes(buf[:-6])).digest()[:6] != bytes(buf[-6:]):
            return "bad_signature"
        link_id = buf[-13]
        tlow, thigh = struct.unpack("<IH", bytes(buf[-12:-6]))
        ts = tlow + (thigh << 32)
        key = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self._streams.get(key)
        if (last is not None and ts <= last) or (last is None and ts + NEW_STREAM_TOLERANCE < self.state.timestamp):
            return "replayed"
        self._streams[key] = ts
        self.state.timestamp = max(self.state.timestamp, ts)  # as the spec says: never send older than we saw
        return "signed"
