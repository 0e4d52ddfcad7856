"""sd_notify(3) without libsystemd: one AF_UNIX datagram per notification to ``$NOTIFY_SOCKET``.

- ``NOTIFY_SOCKET`` unset (not started by systemd with ``Type=notify``): every call is a no-op.
- ``@name`` is the abstract namespace (sent as ``\\0name``), ``/path`` a socket file. Other addresses (``vsock:``)
  are not supported: one warning, then no-op.
- Nothing here raises into the caller's loop: a failed send (socket gone, queue full: the socket is non-blocking)
  is counted in :attr:`SdNotify.failures` and logged once, then at debug level.
- The watchdog: ``$WATCHDOG_USEC`` (for this process: ``$WATCHDOG_PID`` unset or our pid), to be pinged every
  half of it (:attr:`SdNotify.watchdog_interval_s`), as sd_watchdog_enabled(3) recommends.

:class:`SystemdReporter` is the policy both daemons share (``companion run``, ``companion camera``): READY=1 once,
when the caller's state function first says ready; until then EXTEND_TIMEOUT_USEC while the loop is alive and the
state function says start-up is progressing (so a service that waits for its autopilot is not killed by
``TimeoutStartSec=``, but a hung start-up, or one that cannot succeed, is); after READY,
WATCHDOG=1 at half the watchdog interval only while the state function says healthy; STATUS= on every change.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections import Counter
from collections.abc import Callable, Mapping

log = logging.getLogger("companion.sdnotify")


def _address(value: str) -> str | None:
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    return None


def _positive_int(value: str | None) -> int | None:
    try:
        v = int(value) if value else 0
    except ValueError:
        return None
    return v if v > 0 else None


class SdNotify:
    """The notification socket of this process (see the module docstring). ``environ`` defaults to os.environ."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        raw = env.get("NOTIFY_SOCKET", "")
        self.address = _address(raw) if raw else None
        if raw and self.address is None:
            log.warning("NOTIFY_SOCKET=%r is not supported (only @abstract or /path): no systemd notifications", raw)
        usec = _positive_int(env.get("WATCHDOG_USEC"))
        pid = env.get("WATCHDOG_PID")
        if pid and _positive_int(pid) != os.getpid():
            usec = None  # the watchdog is meant for another process (e.g. our parent)
        self.watchdog_usec = usec if self.address is not None else None
        self.sent: Counter[str] = Counter()  # by first field name: READY, STATUS, WATCHDOG, ...
        self.failures = 0
        self._sock: socket.socket | None = None
        self._last_status: str | None = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1 (half of ``$WATCHDOG_USEC``), or None when no watchdog is expected."""
        return None if self.watchdog_usec is None else self.watchdog_usec / 2e6

    def notify(self, *fields: str) -> bool:
        """Send ``fields`` (``"READY=1"``, ``"STATUS=..."``) as one datagram. True when sent; never raises."""
        if self.address is None or not fields:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto("\n".join(fields).encode("utf-8", "replace"), self.address)
        except Exception as e:  # OSError mostly; anything else must not reach the loop either
            self.failures += 1
            (log.warning if self.failures == 1 else log.debug)(
                "sd_notify to %s failed: %s (further failures counted)", self.address.replace("\0", "@"), e
            )
            self.close()  # a fresh socket next time
            return False
        self.sent[fields[0].split("=", 1)[0]] += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        if status is not None:
            self._last_status = status
            return self.notify("READY=1", f"STATUS={status}")
        return self.notify("READY=1")

    def status(self, text: str, force: bool = False) -> bool:
        """STATUS=text, only when it differs from the last one sent (or ``force``)."""
        if text == self._last_status and not force:
            return False
        ok = self.notify(f"STATUS={text}")
        if ok:
            self._last_status = text
        return ok

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def extend_timeout(self, seconds: float) -> bool:
        return self.notify(f"EXTEND_TIMEOUT_USEC={round(seconds * 1e6)}")

    def stopping(self, status: str = "stopping") -> bool:
        self._last_status = status
        return self.notify("STOPPING=1", f"STATUS={status}")

    def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None


# (ready, healthy, status) at host monotonic time ``now``
StateFn = Callable[[float], tuple[bool, bool, str]]


class SystemdReporter:
    """Call :meth:`tick` from the periodic part of a main loop (it rate-limits itself to ``check_period_s``)."""

    EXTEND_EVERY_S = 5.0  # while not ready: EXTEND_TIMEOUT_USEC this often ...
    EXTEND_BY_S = 30.0  # ... each granting this much more start-up time

    def __init__(self, notifier: SdNotify, state: StateFn, check_period_s: float = 0.1) -> None:
        self.sd = notifier
        self.state = state
        wd = notifier.watchdog_interval_s
        self.check_period_s = check_period_s if wd is None else min(check_period_s, wd / 4)
        self.ready = False
        self.healthy = False
        self._next_check = -1e18
        self._next_watchdog = -1e18
        self._next_extend = -1e18
        self._status_sent_at = -1e18

    def tick(self, now: float) -> None:
        if not self.sd.enabled or now < self._next_check:
            return
        self._next_check = now + self.check_period_s
        try:
            ready, healthy, status = self.state(now)
        except Exception as e:  # a bug in a state function must not stop the pipeline; no WATCHDOG for it
            log.debug("systemd state: %s", e)
            ready, healthy, status = self.ready, False, f"state unknown ({type(e).__name__})"
        sd = self.sd
        changed_health = healthy != self.healthy
        self.healthy = healthy
        if changed_health and self.ready:
            if healthy:
                log.info("systemd: healthy (%s): WATCHDOG=1 sent", status)
            else:
                log.warning("systemd: unhealthy (%s): WATCHDOG=1 withheld", status)
        if ready and not self.ready:
            if sd.ready(status):
                self.ready = True
                self._status_sent_at = now
                log.info("systemd: ready (%s)", status)
        elif (changed_health or now - self._status_sent_at >= 0.5) and sd.status(status):
            self._status_sent_at = now  # STATUS on change, at most twice a second unless health changed
        if not self.ready:
            # Before READY, "healthy" means start-up is progressing normally (e.g. waiting for the autopilot):
            # keep extending; a start-up that is stuck for good (healthy False) runs into TimeoutStartSec=.
            if healthy and now >= self._next_extend and sd.extend_timeout(self.EXTEND_BY_S):
                self._next_extend = now + self.EXTEND_EVERY_S
            return
        interval = sd.watchdog_interval_s
        if healthy and interval is not None and now >= self._next_watchdog:
            sd.watchdog()
            self._next_watchdog = now + interval

    def stopping(self) -> None:
        self.sd.stopping()
        self.sd.close()
