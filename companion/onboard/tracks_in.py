"""Camera feature tracks into the service: the hand-off from the Zenoh thread to the event loop (decoded there,
latest wins), the checks (decodable, stamped near IMU time) and the gap announcement; good frames go to
``on_frame`` (the navigator, through the service)."""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Callable

from companion.adapters.tracks_codec import TrackDecodeError, decode_tracks
from companion.nav.types import TrackFrame
from companion.onboard.health import Svc

TRACK_GAP_S = 1.0  # a longer silence of the camera worker is counted (tracks.gap) and announced


class TrackInput:
    """``filter_time()``: the navigator's sensor time (None before it runs); ``say``: the service's StatusText;
    ``warn(key, fmt, *args)``: a rate-limited log warning; ``recorder``: the onboard Recorder or None."""

    def __init__(
        self,
        cfg,
        counters: Counter[str],
        on_frame: Callable[[TrackFrame], None],
        filter_time: Callable[[], float | None],
        say: Callable[[str], None],
        warn: Callable[..., None],
        recorder=None,
    ) -> None:
        self.cfg = cfg
        self.counters = counters
        self._on_frame, self._filter_time, self._say, self._warn = on_frame, filter_time, say, warn
        self.rec = recorder
        self.loop = None  # the event loop that on_payload hands frames to (None: not running, dropped)
        self.last_t: float | None = None  # sensor time of the newest track message taken
        # Latest-wins slot filled from the Zenoh thread: the payload and what decoding it there gave
        self._pending: tuple[bytes, TrackFrame | TrackDecodeError] | None = None
        self._scheduled = False

    def on_payload(self, payload: bytes) -> None:
        """Zenoh callback: decodes here, off the loop (bounded by ``max_tracks``, an oversized payload refused by
        its size unparsed), and hands the result to the loop (latest wins). No Zenoh calls."""
        loop = self.loop
        if loop is None:
            return
        decoded = self._decode(payload)
        superseded = self._pending is not None
        self._pending = (payload, decoded)
        if superseded:
            self.counters[Svc.TRACKS_SUPERSEDED] += 1
        if not self._scheduled:
            self._scheduled = True
            with contextlib.suppress(RuntimeError):  # loop closing
                loop.call_soon_threadsafe(self._drain)

    def _decode(self, payload: bytes) -> TrackFrame | TrackDecodeError:
        try:
            return decode_tracks(payload, self.cfg.max_tracks)
        except TrackDecodeError as e:
            return e

    def _drain(self) -> None:
        self._scheduled = False
        pending, self._pending = self._pending, None
        if pending is not None:
            self.handle(*pending)

    def handle(self, payload: bytes, decoded: TrackFrame | TrackDecodeError | None = None) -> None:
        """One track message; ``decoded``: what the Zenoh thread made of it (None: decoded here, as in replay)."""
        c = self.counters
        c[Svc.TRACKS_RECEIVED] += 1
        if decoded is None:
            decoded = self._decode(payload)
        # Not recorded when oversized: megabytes a message, and a replay would drop it the same way.
        if self.rec is not None and not (isinstance(decoded, TrackDecodeError) and decoded.reason == "too_many"):
            self.rec.tracks_in(payload)
        if isinstance(decoded, TrackDecodeError):
            c[f"tracks.{decoded.reason}"] += 1
            self._warn(f"tracks.{decoded.reason}", "dropped a track message: %s", decoded.reason)
            return
        frame = decoded
        ft = self._filter_time()
        if ft is not None and abs(frame.time_s - ft) > self.cfg.max_track_age_s:
            c[Svc.TRACKS_TIME_FAR] += 1
            self._warn("tracks.time_far", "dropped tracks stamped %.2f s from IMU time", frame.time_s - ft)
            return
        last = self.last_t
        if last is not None and frame.time_s - last > TRACK_GAP_S:
            c[Svc.TRACKS_GAP] += 1
            self._say(f"camera tracks resumed after {frame.time_s - last:.1f} s")
        self.last_t = frame.time_s if last is None else max(last, frame.time_s)
        self._on_frame(frame)
