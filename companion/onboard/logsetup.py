"""Logging for the daemons (``companion run``, ``companion camera``): one format on a terminal, another in journald.

Under systemd (``$JOURNAL_STREAM`` or ``$INVOCATION_ID`` set) journald stamps every line itself, so our lines carry
no timestamp and no level name but an sd-daemon(3) priority prefix, which journald turns into the entry's
priority (``journalctl -p warning`` then works): ``<3>`` error, ``<4>`` warning, ``<6>`` info, ``<7>`` debug
(``<2>`` critical). Every line of a multi-line record (a traceback) gets the prefix, since journald reads each line
as an entry of its own. Elsewhere: ``2025-01-01 12:00:00,000 INFO companion: ...`` as before.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import TextIO

PLAIN_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
JOURNAL_FORMAT = "%(name)s: %(message)s"


def priority(levelno: int) -> int:
    """syslog priority of a logging level (levels between the standard ones take the lower one's)."""
    if levelno >= logging.CRITICAL:
        return 2
    if levelno >= logging.ERROR:
        return 3
    if levelno >= logging.WARNING:
        return 4
    if levelno >= logging.INFO:
        return 6
    return 7


def under_systemd(environ: Mapping[str, str] | None = None) -> bool:
    """True when started by systemd with output to the journal."""
    env = os.environ if environ is None else environ
    return bool(env.get("JOURNAL_STREAM") or env.get("INVOCATION_ID"))


class JournalFormatter(logging.Formatter):
    """``<priority>name: message``, the prefix repeated on every line."""

    def __init__(self) -> None:
        super().__init__(JOURNAL_FORMAT)

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).splitlines() or [""])


def setup_logging(
    level: str | int = "INFO", environ: Mapping[str, str] | None = None, stream: TextIO | None = None
) -> logging.Handler:
    """Configure the root logger once (replacing handlers a previous call installed). Returns the handler."""
    handler = logging.StreamHandler(sys.stderr if stream is None else stream)
    handler.setFormatter(JournalFormatter() if under_systemd(environ) else logging.Formatter(PLAIN_FORMAT))
    handler._companion = True  # type: ignore[attr-defined]
    root = logging.getLogger()
    for h in [h for h in root.handlers if getattr(h, "_companion", False)]:
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)
    return handler
