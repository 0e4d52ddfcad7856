"""Supervision of the autopilot link: one I/O owner on the event loop, loss detected, reopened every second.

:class:`AutopilotLink` owns the pymavlink connection: it watches the descriptor (``loop.add_reader``), reads what
is available into ``on_message``, marks the link down on EOF, a reset or an OS error, and reopens it from the loop
(:meth:`poll`). It tells the service through two callbacks, never by touching its state."""

from __future__ import annotations

import contextlib
import logging
from collections import Counter
from collections.abc import Callable

from companion.adapters import tcpin
from companion.onboard.config import ServiceConfig
from companion.onboard.health import Svc

log = logging.getLogger("companion")

REOPEN_EVERY_S = 1.0


def open_autopilot_link(cfg: ServiceConfig):
    """The configured autopilot link (first open and every reopen); raises ValueError with one clear line."""
    from companion.adapters.mavlink_io import open_link  # pymavlink's links: not loaded by a replay

    return open_link(
        cfg.link.url,
        source_system=1,
        source_component=cfg.outputs.component_id,
        baud=cfg.link.baud,
        rcvbuf_bytes=cfg.link.udp_rcvbuf_bytes,
    )


class AutopilotLink:
    """The link and its state. ``on_message(msg)`` per message read; ``on_lost(why)`` and ``on_up(conn)`` after
    a loss and a reopen (the service announces them and re-signs the link)."""

    def __init__(
        self,
        cfg: ServiceConfig,
        conn,
        counters: Counter[str],
        on_message: Callable[[object], None],
        on_lost: Callable[[str], None],
        on_up: Callable[[object], None],
        opener: Callable[[ServiceConfig], object] = open_autopilot_link,
    ) -> None:
        self.cfg = cfg
        self.conn = conn
        self.up = conn is not None
        self.counters = counters
        self._on_message, self._on_lost, self._on_up = on_message, on_lost, on_up
        self._open = opener
        self.loop = None
        self.reader_fd: int | None = None
        self._next_reopen = -float("inf")

    def read_available(self) -> None:
        for _ in range(1000):  # bounded: never starve the loop
            if not self.up:
                return
            try:
                msg = self.conn.recv_msg()
            except OSError as e:  # serial device gone, socket error
                self.lost(str(e))
                return
            except Exception as e:  # pymavlink raises on some corrupt input; count it and go on
                self.counters[Svc.MAVLINK_PARSE_ERROR] += 1
                log.debug("parse error: %s", e)
                continue
            if msg is None:
                return
            self._on_message(msg)

    def attach(self, conn, source_system: int | None) -> None:
        """Take a freshly opened connection: watch its descriptor and learn of EOF/resets ourselves."""
        self.conn = conn
        self.up = True
        conn.mav.srcSystem = source_system or conn.mav.srcSystem
        # pymavlink reports a closed TCP peer through these hooks; by default they would try to reconnect
        # inside recv (blocking). Here they only mark the link down; the loop reopens it.
        conn.handle_eof = lambda: self.lost("EOF")
        conn.handle_disconnect = lambda: self.lost("connection reset")
        self.reader_fd = None
        self._watch()

    def _watch(self) -> None:
        fd = getattr(self.conn, "fd", None)
        if self.loop is not None and isinstance(fd, int) and fd >= 0:
            with contextlib.suppress(OSError, ValueError, NotImplementedError):
                self.loop.add_reader(fd, self.read_available)
                self.reader_fd = fd

    def rewatch(self) -> None:
        """Watch the link's current descriptor (tcpin: the accepted client's, not the listening socket's)."""
        self.detach()
        self._watch()

    def detach(self) -> None:
        if self.reader_fd is not None and self.loop is not None:
            with contextlib.suppress(Exception):
                self.loop.remove_reader(self.reader_fd)
        self.reader_fd = None

    def lost(self, why: str) -> None:
        if not self.up:
            return
        self.up = False
        self.counters[Svc.LINK_LOST] += 1
        log.warning("link %s lost (%s); reconnecting", self.cfg.link.url, why)
        self.detach()
        with contextlib.suppress(Exception):
            self.conn.close()
        self._on_lost(why)

    def try_reopen(self) -> None:
        try:
            conn = self._open(self.cfg)
        except ValueError as e:
            self.counters[Svc.LINK_REOPEN_FAILED] += 1
            log.debug("%s", e)
            return
        self.counters[Svc.LINK_REOPENED] += 1
        log.info("link %s up again", self.cfg.link.url)
        self._on_up(conn)

    def poll(self, now: float) -> None:
        """From the loop: reopen a lost link (every second), read a link without a descriptor, follow a tcpin
        link's client."""
        if not self.up:
            if now >= self._next_reopen:
                self.try_reopen()
                self._next_reopen = now + REOPEN_EVERY_S
        elif self.reader_fd is None:
            self.read_available()
        elif tcpin.client_closed(self.conn):  # a tcpin link's client left: listen afresh (reopen)
            self.lost("EOF")
        elif self.conn.fd != self.reader_fd:  # a tcpin link accepted its client: pymavlink swapped fd
            self.rewatch()
