"""FeatureTracks / CameraImage protobuf ⇄ core types (schema: companion/proto/tracks.proto).

The one place where track messages become :class:`~companion.nav.types.TrackFrame`: time µs → s, pixel noise
→ normalized-plane σ. Decoding validates and raises :class:`TrackDecodeError` with a short reason, so callers
can count and drop. protobuf's generated module is imported where a message is made or read: a replay without
tracks, and the service before its first track message, do without protobuf.
"""

from __future__ import annotations

import numpy as np

from companion.adapters.decode import DecodeError, parse_versioned
from companion.nav.types import TrackFrame

SCHEMA_VERSION = 1
DEFAULT_MAX_TRACKS = 1000  # ServiceConfig.max_tracks
# The most one track can take on the wire: a uint64 id as a 10-byte varint and two doubles in packed fields. The
# rest of a message, its scalars (≤ 90 bytes), the packed fields' tags and lengths and a source name, fits in
# HEADER_MAX_BYTES. A longer payload cannot hold max_tracks tracks or fewer, so it is refused before protobuf
# parses (and allocates) it; a shorter one can still hold more, which the count after parsing catches.
TRACK_MAX_BYTES = 10 + 8 + 8
HEADER_MAX_BYTES = 1024


def _schema():
    """protobuf's generated module of tracks.proto, loaded at the first message made or read."""
    from companion.proto import tracks_pb2

    return tracks_pb2


def max_payload_bytes(max_tracks: int) -> int:
    """The longest FeatureTracks payload that can hold ``max_tracks`` tracks (and a source name of ~900 bytes)."""
    return HEADER_MAX_BYTES + TRACK_MAX_BYTES * max_tracks


class TrackDecodeError(DecodeError):
    """A track message that must be dropped; ``reason`` is a counter name."""


def encode_tracks(
    time_usec: int,
    ids: np.ndarray,
    uv: np.ndarray,
    sigma_px: float,
    fx_px: float,
    fy_px: float,
    seq: int,
    camera_id: int = 0,
    source: str = "",
    capture_mono_ns: int = 0,
) -> bytes:
    m = _schema().FeatureTracks(
        version=SCHEMA_VERSION,
        time_usec=int(time_usec),
        camera_id=camera_id,
        seq=seq,
        sigma_px=sigma_px,
        fx_px=fx_px,
        fy_px=fy_px,
        source=source,
        capture_mono_ns=capture_mono_ns,
    )
    m.track_id.extend(np.asarray(ids, dtype=np.uint64).tolist())
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    m.u.extend(uv[:, 0].tolist())
    m.v.extend(uv[:, 1].tolist())
    return m.SerializeToString()


def decode_tracks(payload: bytes, max_tracks: int = DEFAULT_MAX_TRACKS) -> TrackFrame:
    """Bytes → TrackFrame, or :class:`TrackDecodeError` (too_many, decode, version, nan, shape, duplicate_ids,
    sigma). More than ``max_tracks`` tracks is ``too_many``, refused by the payload's size where that shows it."""
    if len(payload) > max_payload_bytes(max_tracks):
        raise TrackDecodeError("too_many")
    m = parse_versioned(_schema().FeatureTracks, payload, SCHEMA_VERSION, TrackDecodeError)
    n = len(m.track_id)
    if max(n, len(m.u), len(m.v)) > max_tracks:
        raise TrackDecodeError("too_many")
    if len(m.u) != n or len(m.v) != n:
        raise TrackDecodeError("shape")
    ids = np.array(m.track_id, dtype=np.int64)
    uv = np.column_stack([np.array(m.u, dtype=float), np.array(m.v, dtype=float)]) if n else np.zeros((0, 2))
    if not np.all(np.isfinite(uv)):
        raise TrackDecodeError("nan")
    if len(np.unique(ids)) != n:
        raise TrackDecodeError("duplicate_ids")
    f = 0.5 * (m.fx_px + m.fy_px)
    sigma_norm = m.sigma_px / f if f > 0 else 0.0
    # The ratio too: a denormal σ over a large focal length underflows to 0, a large σ over a tiny one to inf.
    if not (m.sigma_px > 0 and f > 0 and np.isfinite(m.sigma_px) and np.isfinite(f) and 0 < sigma_norm < np.inf):
        raise TrackDecodeError("sigma")
    return TrackFrame(m.time_usec * 1e-6, ids, uv, sigma_norm, int(m.camera_id), int(m.seq))


def encode_image(time_usec: int, seq: int, image: np.ndarray) -> bytes:
    """A mono8 image as raw bytes (lossless, no codec cost on the simulator side)."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = img.shape[:2]
    return _schema().CameraImage(
        version=SCHEMA_VERSION,
        time_usec=int(time_usec),
        seq=seq,
        encoding="mono8",
        width=w,
        height=h,
        data=img.tobytes(),
    ).SerializeToString()


def decode_image(payload: bytes) -> tuple[int, int, np.ndarray]:
    """Bytes → (time_usec, seq, image); raises :class:`TrackDecodeError` on a bad message."""
    m = parse_versioned(_schema().CameraImage, payload, SCHEMA_VERSION, TrackDecodeError)
    if m.encoding == "mono8":
        if len(m.data) != m.width * m.height:
            raise TrackDecodeError("shape")
        img = np.frombuffer(m.data, dtype=np.uint8).reshape(m.height, m.width)
    elif m.encoding == "png":
        import cv2

        img = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise TrackDecodeError("decode")
    else:
        raise TrackDecodeError("encoding")
    return int(m.time_usec), int(m.seq), img
