"""The track schema round-trips and bad messages are refused with a reason."""

from __future__ import annotations

import numpy as np
import pytest

from companion.adapters.tracks_codec import TrackDecodeError, decode_image, decode_tracks, encode_image, encode_tracks
from companion.proto import tracks_pb2


def test_round_trip() -> None:
    ids = np.array([3, 7, 11])
    uv = np.array([[0.1, -0.2], [0.0, 0.05], [-0.3, 0.2]])
    b = encode_tracks(2_500_000, ids, uv, sigma_px=2.0, fx_px=879.0, fy_px=879.0, seq=42, source="sim")
    f = decode_tracks(b)
    assert f.time_s == 2.5 and f.seq == 42 and f.sigma_norm == pytest.approx(2.0 / 879.0)
    np.testing.assert_array_equal(f.ids, ids)
    np.testing.assert_array_equal(f.uv, uv)


def test_empty_frame_is_valid() -> None:
    f = decode_tracks(encode_tracks(1, np.zeros(0), np.zeros((0, 2)), 1.0, 500.0, 500.0, 0))
    assert len(f.ids) == 0 and f.uv.shape == (0, 2)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda m: setattr(m, "version", 2), "version"),
        (lambda m: m.u.append(0.1), "shape"),
        (lambda m: m.u.__setitem__(0, float("nan")), "nan"),
        (lambda m: m.track_id.__setitem__(1, m.track_id[0]), "duplicate_ids"),
        (lambda m: setattr(m, "sigma_px", 0.0), "sigma"),
    ],
)
def test_bad_messages_refused(mutate, reason: str) -> None:
    m = tracks_pb2.FeatureTracks.FromString(
        encode_tracks(1, np.array([1, 2]), np.array([[0.0, 0.0], [0.1, 0.1]]), 1.0, 500.0, 500.0, 0)
    )
    mutate(m)
    with pytest.raises(TrackDecodeError) as e:
        decode_tracks(m.SerializeToString())
    assert e.value.reason == reason


def test_garbage_refused() -> None:
    with pytest.raises(TrackDecodeError) as e:
        decode_tracks(b"\xff\xff\xff\x07garbage")
    assert e.value.reason == "decode"


def test_image_round_trip() -> None:
    img = (np.arange(480 * 640) % 251).astype(np.uint8).reshape(480, 640)
    t, seq, out = decode_image(encode_image(123, 9, img))
    assert (t, seq) == (123, 9)
    np.testing.assert_array_equal(out, img)


def _tracks(n: int, big: bool = False) -> bytes:
    ids = np.arange(n, dtype=np.uint64) + (np.uint64(2**63) if big else np.uint64(1))
    uv = np.random.default_rng(0).uniform(-0.5, 0.5, (n, 2))
    return encode_tracks(1_000_000, ids, uv, 1.0, 500.0, 500.0, 0, source="x" * 64)


def test_oversized_message_refused_unparsed(monkeypatch) -> None:
    """100,000 tracks (1.9 MB) are refused by their size: protobuf never parses them."""
    from companion.adapters import tracks_codec

    payload = _tracks(100_000)
    assert len(payload) > tracks_codec.max_payload_bytes(1000)
    parsed = []
    real = tracks_pb2.FeatureTracks.FromString
    monkeypatch.setattr(tracks_pb2.FeatureTracks, "FromString", lambda b: parsed.append(1) or real(b))
    with pytest.raises(TrackDecodeError) as e:
        decode_tracks(payload, max_tracks=1000)
    assert e.value.reason == "too_many" and parsed == []
    with pytest.raises(TrackDecodeError) as e:
        decode_tracks(payload)  # the default cap: 1000
    assert e.value.reason == "too_many"


@pytest.mark.parametrize("big", [False, True], ids=["small_ids", "64bit_ids"])
def test_track_cap_exact(big: bool) -> None:
    """The size bound holds the largest encoding of max_tracks tracks (10-byte ids, a long source name) and the
    count after parsing refuses one more, however small its encoding."""
    from companion.adapters.tracks_codec import max_payload_bytes

    assert len(_tracks(1000, big)) <= max_payload_bytes(1000)
    assert len(decode_tracks(_tracks(1000, big), max_tracks=1000).ids) == 1000
    assert len(_tracks(1001, big)) <= max_payload_bytes(1001)
    with pytest.raises(TrackDecodeError) as e:
        decode_tracks(_tracks(1001, big), max_tracks=1000)
    assert e.value.reason == "too_many"
    assert len(decode_tracks(_tracks(1001, big), max_tracks=1001).ids) == 1001
