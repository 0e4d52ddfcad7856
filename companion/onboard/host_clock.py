"""The service's host-clock bookkeeping per IMU sample: the autopilot-to-host clock offset (TIMESYNC answers, the
time-offset file for live cameras), and latencies (sample time → output sent, read → sent, vision).

Off in replay, where arrival is not flight time; nothing of it reaches the navigator."""

from __future__ import annotations

import json
import os
import time
from collections import deque
from pathlib import Path

LATENCY_REF_DECAY = 10_000  # the latency reference forgets 1 ns per this many ns: 100 µs per second
RX_KEPT = 512  # arrival times kept (by IMU time), for processing and vision latency


class HostClock:
    def __init__(self) -> None:
        self._imu_rx_wall: dict[int, float] = {}  # IMU time [µs] → host monotonic arrival [s], the last RX_KEPT
        self._imu_rx_keys: deque[int] = deque()
        self.latency_ms: deque[float] = deque(maxlen=2000)  # sample time → output sent, queueing included
        self.processing_ms: deque[float] = deque(maxlen=2000)  # sample read → output sent
        self.vision_latency_ms: deque[float] = deque(maxlen=500)
        # Latency reference: the largest (autopilot − host) clock offset of the IMU samples, i.e. the least delayed
        # arrival, forgetting 100 µs per second (more than any crystal drifts): (offset ns, host ns when set).
        self._lat_ref: tuple[int, int] = (-(2**63), 0)
        self._offset_ns: deque[tuple[float, int]] = deque(maxlen=4096)  # (mono s, boot_ns − mono_ns)

    def sample(self, time_s: float, wall_ns: int, wall: float) -> None:
        """An IMU sample stamped ``time_s`` (autopilot clock) read at host ``wall_ns`` (= ``wall`` s)."""
        off = round(time_s * 1e9) - wall_ns
        self._offset_ns.append((wall, off))
        ref, ref_ns = self._lat_ref
        if off >= ref - (wall_ns - ref_ns) // LATENCY_REF_DECAY:
            self._lat_ref = (off, wall_ns)

    def arrived(self, time_s: float, wall: float) -> None:
        """The filter advanced to ``time_s``: keep its arrival for the latencies of its outputs."""
        key = round(time_s * 1e6)
        self._imu_rx_wall[key] = wall
        keys = self._imu_rx_keys
        keys.append(key)
        if len(keys) > RX_KEPT:  # oldest first (popping a dict's first key rescans its deleted slots)
            self._imu_rx_wall.pop(keys.popleft(), None)

    def reset(self) -> None:
        """A filter reset (a reboot's clock): the old offset would read as minutes of latency."""
        self._lat_ref = (-(2**63), 0)

    def output(self, t: float) -> None:
        """An output of sample time ``t`` sent now: sample time → now on the host clock, through the least-delayed
        arrival's clock offset, so that time a sample waited in the socket (a service that falls behind its input)
        counts, as it does for the autopilot; and read → sent."""
        ref, ref_ns = self._lat_ref
        if ref_ns == 0:  # no sample since a reset
            return
        now_ns = time.monotonic_ns()
        self.latency_ms.append((now_ns + ref - (now_ns - ref_ns) // LATENCY_REF_DECAY - round(t * 1e9)) * 1e-6)
        rx = self._imu_rx_wall.get(round(t * 1e6))
        if rx is not None:
            self.processing_ms.append((now_ns * 1e-9 - rx) * 1e3)

    def vision_fused(self, frame_time_s: float) -> None:
        """A vision update of the frame stamped ``frame_time_s`` fused now: its IMU sample's arrival → now."""
        rx = self._imu_rx_wall.get(round(frame_time_s * 1e6))
        if rx is not None:
            self.vision_latency_ms.append((time.monotonic() - rx) * 1e3)

    def offset_ns(self) -> int | None:
        """Autopilot boot time − host monotonic time [ns], from IMU arrivals over the last 10 s.

        Each arrival is later than the sample by the link and scheduling latency, so the largest value is the
        least-delayed one: the estimate is biased low by the minimum latency (≈ 0.3 ms on loopback)."""
        if not self._offset_ns:
            return None
        now = time.monotonic()
        recent = [o for t, o in self._offset_ns if now - t < 10.0]
        return max(recent) if recent else None

    def write_offset(self, path: str) -> None:
        """The offset as JSON at ``path``, replaced atomically; raises OSError."""
        off = self.offset_ns()
        if not path or off is None:
            return
        tmp = f"{path}.tmp"
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(tmp).write_text(json.dumps({"offset_ns": off, "updated_mono_ns": time.monotonic_ns(), "source": "IMU"}))
        os.replace(tmp, path)  # readers never see a half-written file

    def queue_sizes(self) -> dict[str, int]:
        return {
            "imu_rx_wall": len(self._imu_rx_wall),
            "clock_offsets": len(self._offset_ns),
            "latency_ms": len(self.latency_ms),
            "processing_ms": len(self.processing_ms),
            "vision_latency_ms": len(self.vision_latency_ms),
        }

    def caps(self) -> dict[str, int]:
        """The largest size of each buffer of :meth:`queue_sizes` (bench/soak.py checks the sizes against them)."""
        return {
            "imu_rx_wall": RX_KEPT,
            "clock_offsets": self._offset_ns.maxlen or 0,
            "latency_ms": self.latency_ms.maxlen or 0,
            "processing_ms": self.processing_ms.maxlen or 0,
            "vision_latency_ms": self.vision_latency_ms.maxlen or 0,
        }

    def trim(self, keep: int) -> None:
        """Keep only the newest ``keep`` entries of each buffer (the fuzzers fork a service per input)."""
        for buf in (self._offset_ns, self.latency_ms, self.processing_ms, self.vision_latency_ms):
            while len(buf) > keep:
                buf.popleft()
        keys = self._imu_rx_keys
        while len(keys) > keep:
            self._imu_rx_wall.pop(keys.popleft(), None)
