"""VISION_POSITION_ESTIMATE.reset_counter across processes: it goes on from the last one a previous process sent
(kept in the state directory), so that after a crash and restart it changes and the autopilot knows that our
positions jumped (ArduPilot EKF3 resets its external-nav state on a new counter)."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from companion.onboard.health import Svc

log = logging.getLogger(__name__)

RESET_COUNTER_FILE = "vpe_reset_counter"  # in the state directory: the last reset_counter sent


class ResetCounterStore:
    """``base``: what this process adds to its own resets; :meth:`sent` records each new value sent (atomically, so
    the next process never reads half a number). Unreadable or unwritable files are counted, never fatal. A replay
    touches no file: its base is the one the flight recorded (``/control/in`` op ``reset_counter_base``)."""

    def __init__(
        self, state_directory: str, counters: Counter, warn: Callable[..., None], replay: bool = False
    ) -> None:
        self._file = Path(state_directory) / RESET_COUNTER_FILE if state_directory and not replay else None
        self._counters = counters
        self._warn = warn
        self._sent: int | None = None
        self.base = self._load() + 1 if not replay else 0

    def _load(self) -> int:
        """The last reset_counter a previous process sent, −1 when none did (or its file is unreadable: counted)."""
        if self._file is None:
            return -1
        try:
            return int(self._file.read_text().strip()) & 0xFF
        except (FileNotFoundError, NotADirectoryError):
            return -1  # no previous process (or none that sent one)
        except (OSError, ValueError) as e:  # a path the system refuses (a name too long) is unreadable too
            self._counters[Svc.RESET_COUNTER_FILE_BAD] += 1
            log.warning("cannot read %s (%s): reset_counter starts at 0", self._file, e)
            return -1

    def sent(self, rc: int) -> None:
        if rc == self._sent:
            return
        self._sent = rc
        if self._file is None:
            return
        tmp = self._file.with_suffix(".tmp")
        try:
            self._file.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(f"{rc}\n")
            tmp.replace(self._file)
        except OSError as e:
            self._counters[Svc.RESET_COUNTER_FILE_WRITE_FAILED] += 1
            self._warn("reset_counter_file", "cannot write %s: %s", self._file, e)
