"""What the service says: STATUSTEXT to the autopilot and the ground station, logged at the same severity.

:class:`StatusText` is the one way our collaborators (fault watch, ground station, link supervision) say
something; they hold it, not the service."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from companion.adapters.mavlink_dialect import mavlink
from companion.onboard.health import Severity

log = logging.getLogger("companion")

STATUSTEXT_LEN = 50  # bytes of text in one STATUSTEXT
MAX_STATUSTEXT_CHUNKS = 6  # a longer text is cut (the log has it whole): a radio link is not for essays


def statustext_chunks(text: str, severity: int, msg_id: int) -> list:
    """STATUSTEXT messages carrying ``text`` (UTF-8): one with ``id`` 0 when it fits 50 bytes, else MAVLink 2
    chunks that a ground station reassembles: ``id`` = ``msg_id`` (1..65535) on each, ``chunk_seq`` 0, 1, 2...,
    the last one shorter than 50 bytes (an empty one after a text of whole chunks). At most
    ``MAX_STATUSTEXT_CHUNKS``; the text is cut on a character boundary beyond that."""
    raw = text.encode()
    if len(raw) <= STATUSTEXT_LEN:
        return [mavlink.MAVLink_statustext_message(severity, raw, 0, 0)]
    limit = STATUSTEXT_LEN * MAX_STATUSTEXT_CHUNKS - 1  # room for the shorter last chunk
    if len(raw) > limit:
        raw = raw[:limit].decode(errors="ignore").encode()
    n = len(raw) // STATUSTEXT_LEN + 1
    return [
        mavlink.MAVLink_statustext_message(severity, raw[i * STATUSTEXT_LEN : (i + 1) * STATUSTEXT_LEN], msg_id, i)
        for i in range(n)
    ]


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
