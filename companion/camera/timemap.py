"""Host monotonic time → autopilot clock, from the offset file the service keeps up to date.

The service estimates the offset between the autopilot's clock and this host's ``CLOCK_MONOTONIC`` (from
TIMESYNC round trips, or from SYSTEM_TIME when the autopilot does not answer TIMESYNC) and writes

    {"offset_ns": <int>, "updated_mono_ns": <int>, "source": "TIMESYNC" | "SYSTEM_TIME"}

so that ``autopilot_time_ns = mono_ns + offset_ns``. ``CLOCK_MONOTONIC`` is system-wide on Linux, so the
service's ``updated_mono_ns`` and this process's ``time.monotonic_ns()`` are on the same clock.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

REREAD_INTERVAL_NS = 1_000_000_000  # the file is read at most once a second


@dataclass(frozen=True, slots=True)
class TimeOffset:
    offset_ns: int
    updated_mono_ns: int
    source: str


class TimeMap:
    """Maps capture stamps to autopilot time; keeps the last mapping it knew when the file goes away or stale."""

    def __init__(self, path: str | Path, max_age_s: float = 10.0, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.path = Path(path)
        self.max_age_ns = int(max_age_s * 1e9)
        self._clock = clock
        self._last_read_ns: int | None = None
        self.offset: TimeOffset | None = None
        self.read_errors = 0  # unreadable or malformed file contents (the file missing is not an error)

    def _reload(self, now_ns: int) -> None:
        if self._last_read_ns is not None and now_ns - self._last_read_ns < REREAD_INTERVAL_NS:
            return
        self._last_read_ns = now_ns
        try:
            d = json.loads(self.path.read_text())
            off, upd, src = d["offset_ns"], d["updated_mono_ns"], d.get("source", "")
            if not all(isinstance(v, int) and not isinstance(v, bool) for v in (off, upd)):
                raise TypeError("offset_ns and updated_mono_ns must be integers")
            self.offset = TimeOffset(off, upd, str(src))
        except FileNotFoundError:
            pass
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            # A torn or foreign file: keep the mapping we had (the service should write by rename).
            self.read_errors += 1

    def state(self) -> str:
        """One of "none" (never had a mapping), "fresh", "stale" (older than max_age_s, still used)."""
        self._reload(self._clock())
        if self.offset is None:
            return "none"
        return "stale" if self._clock() - self.offset.updated_mono_ns > self.max_age_ns else "fresh"

    def to_time_usec(self, mono_ns: int) -> int | None:
        """Autopilot time [µs] of a host monotonic stamp, or None when no mapping was ever known."""
        self._reload(self._clock())
        if self.offset is None:
            return None
        t_ns = mono_ns + self.offset.offset_ns
        return t_ns // 1000 if t_ns >= 0 else None
