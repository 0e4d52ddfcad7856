"""What the service says: STATUSTEXT to the autopilot and the ground station, logged at the same severity.

:class:`StatusText` is the one way our collaborators (fault watch, ground station, link supervision) say
something; they hold it, not the service."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from companion.onboard.gcs import statustext_chunks
from companion.onboard.health import Severity

log = logging.getLogger("companion")


class StatusText:
    """``say(text, severity)``: logs ``text`` at the severity's level (unless the caller ``logged`` it already)
    and sends it as ``companion: text``, chunked, through ``send`` while ``can_send()``."""

    def __init__(self, send: Callable[[object], None], can_send: Callable[[], bool]) -> None:
        self._send = send
        self._can_send = can_send
        self._id = 0  # the id of the last chunked STATUSTEXT

    def say(self, text: str, severity: int = Severity.INFO, logged: bool = False) -> None:
        sev = Severity(severity)
        if not logged:
            log.log(sev.log_level, "%s", text)
        if self._can_send():
            self._id = self._id % 0xFFFF + 1  # 1..65535: 0 means "not chunked"
            for m in statustext_chunks("companion: " + text, int(sev), self._id):
                self._send(m)

    __call__ = say


class LimitedWarnings:
    """Log warnings at most every ``every_s`` of host time per key (the rest are counted by the caller)."""

    def __init__(self, logger: logging.Logger, every_s: float = 10.0) -> None:
        self._log = logger
        self.every_s = every_s
        self._next: dict[str, float] = {}

    def warn(self, key: str, fmt: str, *args) -> None:
        now = time.monotonic()
        if now >= self._next.get(key, 0.0):
            self._next[key] = now + self.every_s
            self._log.warning(fmt + f" (further ones counted, reported every {self.every_s:g} s)", *args)
