"""Fuzz target 2: feature-track payloads → ``decode_tracks`` → ``Navigator.frame`` (directly, or through
``CompanionService.handle_tracks`` as the Zenoh callback delivers them).

Each program starts from a fresh copy of a warm service (vision on, 6 s of the paper flight with ideal tracks
behind it) cut just before a frame that, unmutated, is fused: so the first payload reaches the epipolar solver,
the IEKF update and the clone logic. A program is 1–4 payloads for the next simulated frames (IMU samples up to
each frame's time go in between): the frame's valid message, the message with adversarial fields (version, time,
σ and focal lengths, duplicate or 64-bit ids, NaN/inf/huge/degenerate coordinates, ragged arrays, track counts
around and far beyond the cap), its bytes damaged (flips, cuts, insertions, a second message concatenated:
protobuf merges them), or random bytes.

Properties checked by :func:`run_program`:
1. ``decode_tracks`` returns a well-formed TrackFrame (finite (N, 2) coordinates, unique int64 ids, finite σ > 0,
   at most ``DEFAULT_MAX_TRACKS`` tracks) or raises :class:`TrackDecodeError` with a known reason, ``too_many`` for
   a payload longer than the cap's size bound; nothing else escapes, here or in the navigator;
2. every payload handed to the service is counted: ``tracks.received`` and exactly one of ``tracks.<reason>``,
   ``tracks.time_far`` or the navigator's ``frame.received``;
3. the filter state stays finite afterwards (``nav.filter`` None or healthy, ``estimate()`` finite).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from companion.adapters.tracks_codec import (
    DEFAULT_MAX_TRACKS,
    SCHEMA_VERSION,
    TrackDecodeError,
    decode_tracks,
    encode_tracks,
    max_payload_bytes,
)
from companion.nav.types import TrackFrame
from companion.proto import tracks_pb2

from .common import ADVERSARIAL_FLOAT64, Reader, all_finite, trim_observability
from .mavlink_target import check_finite

REASONS = frozenset({"too_many", "decode", "version", "nan", "shape", "duplicate_ids", "sigma"})
PAYLOAD_KINDS = ("valid", "fields", "fields", "fields", "bytes", "bytes", "random")
FIELD_MUTATIONS = (
    "version", "time", "time", "camera_id", "seq", "sigma_px", "fx_px", "fy_px", "ids_dup", "ids_big", "ids_drop",
    "uv_value", "uv_value", "uv_same", "uv_scale", "uv_ragged", "empty", "source", "capture", "subset", "oversize",
)  # fmt: skip
# Track counts around the cap (DEFAULT_MAX_TRACKS) and far beyond it (a peer flooding 100,000 tracks a message);
# a source name long enough to push a few tracks past the payload size bound.
OVERSIZE = (999, 1000, 1001, 4000, 100_000, -30_000)
BYTE_MUTATIONS = ("flip", "truncate", "insert", "duplicate_chunk", "concat", "concat_other")
TIME_OFFSETS_US = (0, 0, 1, -1, -10_000, -400_000, -600_000, 100_000, 1_900_000, 2_100_000, -2_100_000, 10**12)
TIME_ABS_US = (0, 1, 2**53, 2**63, 2**64 - 1)
ID_VALUES = (0, 1, 2**31, 2**32, 2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1)
MAX_PAYLOADS = 4


@dataclass
class Payload:
    """One track message: ``kind`` (see PAYLOAD_KINDS), field mutations [(name, value)], byte mutations
    [(name, position, data)], or the random bytes themselves."""

    kind: str = "valid"
    fields: list = field(default_factory=list)
    damage: list = field(default_factory=list)
    data: bytes = b""
    direct: bool = False  # straight to Navigator.frame (no time_far check) instead of through the service


@dataclass
class TracksProgram:
    payloads: list[Payload] = field(default_factory=list)


# -- the template ------------------------------------------------------------------------------------------------
@dataclass
class _Template:
    blob: bytes
    events: list  # (time, kind, item) after the cut: IMU samples and frames
    frames: list[TrackFrame]  # the frames in ``events``, in order
    fx_px: float
    sigma_px: float

    def fork(self):
        from .mavlink_target import restore

        return restore(self.blob, 1)


_TEMPLATE: _Template | None = None


def template() -> _Template:
    global _TEMPLATE
    if _TEMPLATE is not None:
        return _TEMPLATE
    from sitl.scenarios import make_scenario, simulate

    from .mavlink_target import new_service, snapshot

    sc = make_scenario("paper", duration_s=12.0)
    sim = simulate(sc, 0, camera=True, t_end_s=10.0)
    fx, sig = sc.camera.fx_px, sc.camera.pixel_sigma
    events = sim.events()

    def payload(fr: TrackFrame) -> bytes:
        return encode_tracks(round(fr.time_s * 1e6), fr.ids, fr.uv, sig, fx, fx, fr.seq, source="sim-ideal")

    def fresh():
        svc = new_service("RAW_IMU")
        svc.target_system = 1
        return svc

    # A rehearsal finds the first frame after 5 s that is fused; the template stops just before it.
    svc = fresh()
    cut = None
    for i, (t, kind, x) in enumerate(events):
        if kind == sim.FRAME:
            before = svc.nav.counters["vision.fused"]
            svc.handle_tracks(payload(x))
            if t > 5.0 and svc.nav.counters["vision.fused"] > before:
                cut = i
                break
        elif kind == sim.IMU:
            svc.process_imu(x)
        else:
            svc.process_gps(x)
    assert cut is not None, "no vision update in the rehearsal"
    svc = fresh()
    for _, kind, x in events[:cut]:
        if kind == sim.FRAME:
            svc.handle_tracks(payload(x))
        elif kind == sim.IMU:
            svc.process_imu(x)
        else:
            svc.process_gps(x)
    assert svc.nav.initialized and svc.nav.vision.key_frame is not None
    trim_observability(svc)
    rest = events[cut:]
    frames = [x for _, kind, x in rest if kind == sim.FRAME][: MAX_PAYLOADS + 1]
    _TEMPLATE = _Template(snapshot(svc), rest, frames, fx, sig)
    return _TEMPLATE


# -- payloads ----------------------------------------------------------------------------------------------------
def _message(fr: TrackFrame, tpl: _Template) -> tracks_pb2.FeatureTracks:
    m = tracks_pb2.FeatureTracks(
        version=SCHEMA_VERSION, time_usec=round(fr.time_s * 1e6), camera_id=0, seq=fr.seq, sigma_px=tpl.sigma_px,
        fx_px=tpl.fx_px, fy_px=tpl.fx_px, source="sim-ideal",
    )  # fmt: skip
    m.track_id.extend(fr.ids.tolist())
    m.u.extend(fr.uv[:, 0].tolist())
    m.v.extend(fr.uv[:, 1].tolist())
    return m


def _mutate_fields(m: tracks_pb2.FeatureTracks, mutations: list) -> None:
    n = len(m.track_id)
    for name, value in mutations:
        if name == "version":
            m.version = value & 0xFFFFFFFF
        elif name == "time":
            how, v = value
            t = m.time_usec + v if how == "offset" else v
            m.time_usec = max(0, min(2**64 - 1, t))
        elif name in ("camera_id",):
            m.camera_id = value & 0xFFFFFFFF
        elif name == "seq":
            m.seq = value & (2**64 - 1)
        elif name in ("sigma_px", "fx_px", "fy_px"):
            setattr(m, name, value)
        elif name == "ids_dup" and n >= 2:
            i, j = value % n, (value // n + 1) % n
            m.track_id[j] = m.track_id[i]
        elif name == "ids_big" and n:
            i, v = value
            m.track_id[i % n] = v & (2**64 - 1)
        elif name == "ids_drop" and n:
            del m.track_id[value % n]
        elif name == "uv_value" and n:
            i, which, v = value
            (m.u if which else m.v)[i % n] = v
        elif name == "uv_same" and n:
            u, v = m.u[0], m.v[0]
            for k in range(n):
                m.u[k], m.v[k] = u, v
        elif name == "uv_scale" and n:
            for k in range(n):
                m.u[k] *= value
                m.v[k] *= value
        elif name == "uv_ragged":
            (m.u if value % 2 else m.v).append(0.0)
        elif name == "empty":
            del m.track_id[:]
            del m.u[:]
            del m.v[:]
        elif name == "source":
            m.source = value
        elif name == "capture":
            m.capture_mono_ns = value & (2**64 - 1)
        elif name == "oversize":
            if value < 0:  # a long source name instead of tracks
                m.source = "s" * -value
            elif value > n:  # ids past any the template uses (the count is refused before duplicates are)
                m.track_id.extend(range(2**62, 2**62 + value - n))
                m.u.extend([0.01] * (value - n))
                m.v.extend([-0.02] * (value - n))
        elif name == "subset" and n:
            keep = max(0, min(n, value))
            del m.track_id[keep:]
            del m.u[keep:]
            del m.v[keep:]
        n = len(m.track_id)


def _damage(b: bytes, damage: list, other: bytes) -> bytes:
    for name, pos, data in damage:
        if name == "flip" and b:
            i = pos % len(b)
            b = b[:i] + bytes([b[i] ^ (data[0] if data and data[0] else 1)]) + b[i + 1 :]
        elif name == "truncate" and b:
            b = b[: pos % len(b)]
        elif name == "insert":
            i = pos % (len(b) + 1)
            b = b[:i] + data + b[i:]
        elif name == "duplicate_chunk" and b:
            i = pos % len(b)
            b = b[:i] + b[i : i + 1 + (data[0] if data else 7)] + b[i:]
        elif name == "concat":
            b = b + b
        elif name == "concat_other":
            b = b + other
    return b


def build_payload(p: Payload, fr: TrackFrame, tpl: _Template, other: bytes) -> bytes:
    if p.kind == "random":
        return p.data
    m = _message(fr, tpl)
    if p.kind == "fields":
        _mutate_fields(m, p.fields)
    b = m.SerializeToString()
    if p.kind == "bytes":
        b = _damage(b, p.damage, other)
    return b


# -- running -----------------------------------------------------------------------------------------------------
def check_decoded(payload: bytes) -> TrackFrame | None:
    """Property 1 on one payload; the frame, or None when it was refused (with a known reason)."""
    try:
        fr = decode_tracks(payload)
    except TrackDecodeError as e:
        assert e.reason in REASONS, f"unknown reason {e.reason!r}"
        too_long = len(payload) > max_payload_bytes(DEFAULT_MAX_TRACKS)
        assert e.reason == "too_many" or not too_long, f"{len(payload)} bytes refused as {e.reason}, not too_many"
        return None
    n = len(fr.ids)
    assert n <= DEFAULT_MAX_TRACKS and len(payload) <= max_payload_bytes(DEFAULT_MAX_TRACKS), n
    assert fr.ids.dtype == np.int64 and fr.ids.shape == (n,) and len(np.unique(fr.ids)) == n
    assert fr.uv.shape == (n, 2) and all_finite(fr.uv), "coordinates"
    assert math.isfinite(fr.time_s) and fr.time_s >= 0.0
    assert math.isfinite(fr.sigma_norm) and fr.sigma_norm > 0.0, f"sigma_norm {fr.sigma_norm}"
    return fr


def run_program(prog: TracksProgram) -> object:
    tpl = template()
    svc = tpl.fork()
    events = iter(tpl.events)
    other = b""
    for k, p in enumerate(prog.payloads[:MAX_PAYLOADS]):
        fr0 = tpl.frames[k]
        for _, kind, x in events:  # IMU (and GPS) up to this frame; the frame itself is replaced by the payload
            if kind == 2:
                break
            if kind == 0:
                svc.process_imu(x)
            else:
                svc.process_gps(x)
        payload = build_payload(p, fr0, tpl, other)
        other = payload
        fr = check_decoded(payload)
        c0, n0 = Counter(svc.counters), Counter(svc.nav.counters)
        if p.direct:
            if fr is not None:
                svc.nav.frame(fr)
                svc.drain_events()
                assert svc.nav.counters["frame.received"] == n0["frame.received"] + 1
        else:
            svc.handle_tracks(payload)
            c, n = svc.counters - c0, svc.nav.counters - n0
            assert c["tracks.received"] == 1
            outcomes = sum(c[f"tracks.{r}"] for r in REASONS) + c["tracks.time_far"] + n["frame.received"]
            assert outcomes == 1, (dict(c), dict(n))
            assert (fr is None) == (sum(c[f"tracks.{r}"] for r in REASONS) == 1)
        check_finite(svc.nav)
    now = time.monotonic()
    svc.health()
    svc.summary()
    svc.heartbeat()
    svc.ground.tick(now)
    check_finite(svc.nav)
    return svc


# -- bytes → program ---------------------------------------------------------------------------------------------
def _field_mutation(r: Reader) -> tuple[str, object]:
    name = r.choice(FIELD_MUTATIONS)
    if name == "version":
        v = r.choice((0, 2, 255, 2**32 - 1))
    elif name == "time":
        v = ("offset", r.choice(TIME_OFFSETS_US)) if r.chance(3, 4) else ("abs", r.choice(TIME_ABS_US))
    elif name in ("camera_id", "seq", "capture"):
        v = r.choice((0, 1, 2**32 - 1, 2**63, 2**64 - 1))
    elif name in ("sigma_px", "fx_px", "fy_px"):
        v = r.choice(ADVERSARIAL_FLOAT64) if r.chance(3, 4) else r.float64()
        v = -v if r.chance(1, 4) else v
    elif name == "ids_dup":
        v = r.uint(2)
    elif name == "ids_big":
        v = (r.u8(), r.choice(ID_VALUES) if r.chance(3, 4) else r.uint(8))
    elif name in ("ids_drop", "uv_ragged"):
        v = r.u8()
    elif name == "uv_value":
        x = r.choice(ADVERSARIAL_FLOAT64) if r.chance(3, 4) else r.float64()
        v = (r.u8(), r.u8() % 2, -x if r.chance(1, 4) else x)
    elif name == "uv_scale":
        v = r.choice((0.0, -1.0, 1e-9, 1e-3, 1e3, 1e9, 1e300, 1e-300))
    elif name == "source":
        v = r.blob(12).decode("latin-1")
    elif name == "subset":
        v = r.choice((0, 1, 2, 5, 9, 10, 11, 20))
    elif name == "oversize":
        v = r.choice(OVERSIZE)
    else:
        v = 0
    return name, v


def program_from_bytes(data: bytes) -> TracksProgram:
    r = Reader(data)
    prog = TracksProgram()
    n = 1 + r.below(MAX_PAYLOADS)
    for _ in range(n):
        head = r.u8()
        kind = PAYLOAD_KINDS[head % len(PAYLOAD_KINDS)]
        p = Payload(kind, direct=bool(head & 0x80))
        if kind == "fields":
            p.fields = [_field_mutation(r) for _ in range(1 + r.below(4))]
        elif kind == "bytes":
            p.damage = [(r.choice(BYTE_MUTATIONS), r.uint(2), r.blob(8)) for _ in range(1 + r.below(3))]
        elif kind == "random":
            p.data = r.blob(200)
        prog.payloads.append(p)
    return prog


DEEP_SHARE = 32  # of 256: the share of inputs run as whole programs (the rest: one payload, the decoder alone)


def fuzz_one(data: bytes) -> None:
    """One input. A whole program (fork, IMU, decoder, navigator, vision update) costs ~100× one decode, so 1/8
    of the inputs are programs and 7/8 a single payload (the frame's message mutated, or the raw bytes) checked
    by the decoder alone; the first byte decides."""
    if data[:1] < bytes([DEEP_SHARE]):
        run_program(program_from_bytes(data[1:]))
        return
    prog = program_from_bytes(data[1:])
    p = prog.payloads[0]
    tpl = template()
    check_decoded(data[2:] if p.kind == "random" else build_payload(p, tpl.frames[0], tpl, b""))
