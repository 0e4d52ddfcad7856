"""`companion run` while its navigation core loads: the autopilot link open, our HEARTBEAT sent and every frame that
arrives held, in order, with its host receive time, until the service exists to take them.

The core (the service, the compiled per-sample kernel, filterpy and scipy) is imported on a background thread; this
thread imports nothing meanwhile, so the two never wait on each other's import locks. The frames held are handed to
:meth:`CompanionService.handle` with the receive time read here, before any frame read later: the service records
and uses them exactly as if it had read them itself, so the recording replays as the flight ran. The hold is bounded
(:data:`MAX_HELD`): past it the oldest frame is dropped and counted (``startup.dropped``), never queued without
limit. At the autopilot's first HEARTBEAT our IMU and GPS rates are asked for, as the service asks for them: the
frames held are then the stream the navigator needs, not the autopilot's default (often 1 Hz) one, and a core that
comes up in flight starts on a dense IMU history. On a signed autopilot link the frames are not held (they were
parsed before the key was installed, so unverified) but dropped and counted (``startup.unverified``).
"""

from __future__ import annotations

import importlib
import logging
import select
import threading
import time
from collections import Counter, deque
from collections.abc import Callable

from companion.adapters.mavlink_dialect import mavlink
from companion.adapters.mavlink_out import MavlinkOut
from companion.adapters.sdnotify import SdNotify, SystemdReporter
from companion.onboard.config import ServiceConfig
from companion.onboard.health import Svc
from companion.onboard.imu_choice import imu_for_autopilot
from companion.onboard.link import open_autopilot_link

log = logging.getLogger("companion")

# 10 s of 400 Hz IMU with its GPS: beyond a start-up that compiles the kernel afresh on a Pi, small in memory
MAX_HELD = 4096
POLL_S = 0.02  # the longest wait for a frame: HEARTBEAT, a stop request and the loader are checked this often


def core_modules(cfg: ServiceConfig) -> tuple[str, ...]:
    """What the daemon loads before its loop: the service and its core, the recorder (the ground station, light,
    is made before the link), and what the core imports only at first use (filterpy's Kalman filter at the first
    update, protobuf's track schema at the first track message): loaded here, the first GPS fix and the first
    camera frame in flight do not wait for an import."""
    return ("companion.onboard.daemon", "filterpy.kalman",
            *(("companion.proto.tracks_pb2",) if cfg.zenoh.enabled else ()),
            *(("companion.onboard.recording",) if cfg.recording.enabled else ()))  # fmt: skip


def open_first_link(cfg: ServiceConfig):
    """The autopilot link at start, or None for a TCP server or serial device that is not there yet (a daemon waits
    for it: the service reopens it every second). Raises ValueError with one line for any other link that fails."""
    try:
        return open_autopilot_link(cfg)
    except ValueError as e:
        if not cfg.link.url.startswith(("tcp:", "/dev/")):
            raise
        log.warning("%s; retrying every second", e)
        return None


class EarlyLink:
    """The autopilot link before the service: HEARTBEAT at ``outputs.heartbeat_hz``, frames held with their host
    receive time (:attr:`held`), parse errors and drops counted (:attr:`counters`, merged into the service's)."""

    def __init__(self, cfg: ServiceConfig, conn, max_held: int = MAX_HELD,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.cfg = cfg
        self.conn = conn
        self.max_held = max_held
        self.clock = clock
        self.held: deque[tuple[object, float]] = deque(maxlen=max_held)
        self.counters: Counter[str] = Counter()
        self.hold = not (cfg.signing.enabled and cfg.signing.autopilot)
        self.out = MavlinkOut(lambda: self.conn.mav) if conn is not None else None
        self._next_hb = -float("inf")
        self.asked_streams = False

    def heartbeat(self, now: float) -> None:
        """Our HEARTBEAT (BOOT, heading unknown) when one is due: the service sends STANDBY once it listens."""
        if self.out is None or now < self._next_hb:
            return
        self._next_hb = now + 1.0 / self.cfg.outputs.heartbeat_hz
        try:
            self.conn.mav.send(self.out.heartbeat(False, 0, booting=True))
            self.counters[Svc.STARTUP_TX_HEARTBEAT] += 1
        except OSError:
            self.counters[Svc.TX_ERROR] += 1

    def read(self, wait_s: float) -> None:
        """What the link has, waiting up to ``wait_s`` for it (a descriptor: select; otherwise a short sleep)."""
        if self.conn is None:
            time.sleep(wait_s)
            return
        fd = getattr(self.conn, "fd", None)
        if isinstance(fd, int) and fd >= 0:
            try:
                ready, _, _ = select.select([fd], [], [], wait_s)
            except (OSError, ValueError):
                ready = [fd]  # let recv_msg say what is wrong
            if not ready:
                return
        else:
            time.sleep(min(wait_s, 0.002))
        for _ in range(1000):  # bounded, as the live reader
            try:
                msg = self.conn.recv_msg()
            except OSError:
                return  # the service's link supervision finds the loss and reopens
            except Exception:  # pymavlink raises on some corrupt input, counted as the live reader counts it
                self.counters[Svc.MAVLINK_PARSE_ERROR] += 1
                continue
            if msg is None:
                return
            self.take(msg, self.clock())

    def ask_streams(self, system: int, autopilot: int) -> None:
        """SET_MESSAGE_INTERVAL for our IMU message (:func:`companion.onboard.imu_choice.imu_for_autopilot`, as the
        service chooses it) and GPS, under the vehicle's system id."""
        self.asked_streams = True
        if self.out is None:
            return
        cfg = self.cfg
        name = imu_for_autopilot(cfg.imu, autopilot)
        self.conn.mav.srcSystem = system
        try:
            for m in self.out.stream_requests(system, name, cfg.imu.rate_hz, cfg.gps.rate_hz, True):
                self.conn.mav.send(m)
            self.counters[Svc.STARTUP_TX_STREAM_REQUEST] += 1
        except OSError:
            self.counters[Svc.TX_ERROR] += 1

    def take(self, msg, now: float) -> None:
        """Hold one frame; when full, the oldest goes (counted): the service starts on the freshest inputs. The
        autopilot's first HEARTBEAT asks for our streams (:meth:`ask_streams`; not on a signed link, where it is
        unverified)."""
        if not self.hold:
            self.counters[Svc.STARTUP_UNVERIFIED] += 1
            return
        if (not self.asked_streams and msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1
                and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID):  # fmt: skip
            self.ask_streams(msg.get_srcSystem(), msg.autopilot)
        if len(self.held) == self.max_held:
            self.counters[Svc.STARTUP_DROPPED] += 1
        self.held.append((msg, now))


class CoreLoader(threading.Thread):
    """Imports ``modules`` in the background; :attr:`error` is the exception that stopped it, if any."""

    def __init__(self, modules: tuple[str, ...]) -> None:
        super().__init__(name="companion-core-import", daemon=True)
        self.modules = modules
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            for m in self.modules:
                importlib.import_module(m)
        except BaseException as e:  # handed to the main thread, which raises it
            self.error = e


def wait_for_core(early: EarlyLink, loader: CoreLoader, stop: threading.Event, notify: SdNotify | None = None) -> bool:
    """:func:`serve_until_loaded`, telling systemd (``notify``: this process's notification socket by default)."""
    own = notify is None
    notify = SdNotify() if own else notify
    try:
        return serve_until_loaded(early, loader, stop, notify)
    finally:
        if own:
            notify.close()


def serve_until_loaded(early: EarlyLink, loader: CoreLoader, stop: threading.Event, notify: SdNotify) -> bool:
    """Serve the link until ``loader`` is done (True) or ``stop`` is set (False, once the loader is done: the
    interpreter must not exit in the middle of an import). Raises what the loader raised. The first HEARTBEAT goes
    out before the loader starts: what is loaded by then is what `companion run` needs to wait for the autopilot.
    systemd hears the daemon's own start-up policy (:class:`SystemdReporter`: not ready, start-up progressing)."""
    state = (False, True, f"waiting for autopilot on {early.cfg.link.url} (navigation core loading)")
    sd = SystemdReporter(notify, lambda now: state)
    early.heartbeat(early.clock())
    loader.start()
    while loader.is_alive() and not stop.is_set():
        now = early.clock()
        early.heartbeat(now)
        sd.tick(now)
        early.read(POLL_S)
    loader.join()
    if loader.error is not None:
        raise loader.error
    return not stop.is_set()
