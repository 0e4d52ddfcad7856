"""The asyncio main loop of ``companion run``: the service's periodic tasks, Zenoh, the fleet publisher, systemd,
and :func:`run_service`, which opens everything and runs until SIGINT/SIGTERM.

The per-sample work happens in the link's reader callback (``companion.onboard.link``); this loop wakes for periodic
tasks (and polls links without a file descriptor)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
import threading
import time
from pathlib import Path

from companion.adapters.sdnotify import SdNotify, SystemdReporter
from companion.nav import kernel
from companion.onboard.config import ServiceConfig, as_json
from companion.onboard.early import EarlyLink, open_first_link
from companion.onboard.health import Severity, Svc
from companion.onboard.service import CompanionService

log = logging.getLogger("companion")


def hand_over(svc: CompanionService, early: EarlyLink) -> None:
    """The frames held while the core loaded, to the service in their order and with their receive times (before
    the loop reads any later frame), and the early counters into the service's."""
    svc.counters.update(early.counters)
    svc.counters[Svc.STARTUP_HELD] += len(early.held)
    while early.held:
        msg, recv_s = early.held.popleft()
        svc.handle(msg, recv_s)


async def run(svc: CompanionService, stop: asyncio.Event, early: EarlyLink | None = None) -> None:
    """Run ``svc`` on the current event loop until ``stop`` is set; ``early``: the link's start-up, handed over
    before the first frame the loop reads."""
    loop = svc.loop = asyncio.get_running_loop()
    cfg = svc.cfg
    link = svc.link
    log.info("configuration: %s", as_json(cfg))
    log.info("per-sample kernel: %s", kernel.STATUS)
    if link.conn is not None:
        svc.attach(link.conn)
    if svc.ground is not None:
        svc.ground.start(loop)
    if early is not None:
        hand_over(svc, early)
    zsession = zsub = None
    if cfg.zenoh.enabled:
        zsession, zsub = open_zenoh(svc)
    svc.zenoh_open = zsession is not None
    fleet = open_fleet(svc, zsession)
    sd = SystemdReporter(SdNotify(), svc.systemd_state)  # no-op unless started by systemd (Type=notify)
    next_hb = next_req = next_sum = next_off = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            link.poll(now)
            if link.up and now >= next_hb:
                svc.heartbeat()
                next_hb = now + 1.0 / cfg.outputs.heartbeat_hz
            if link.up and now >= next_req:
                svc.request_streams()
                svc.warn_slow_imu()
                next_req = now + (1.0 if svc.target_system is None else cfg.request_interval_s)
            if now >= next_sum:
                log.info("%s", svc.summary())
                if svc.rec is not None:
                    svc.rec.health(svc.health())
                next_sum = now + cfg.summary_interval_s
            if svc.rec is not None:
                svc.rec.tick()  # never raises: a write error stops the recording, not the service
                # A write error or the recovery from one, logged by the recorder; held until an autopilot is
                # heard (a full disk at start is found before: a STATUSTEXT then would reach no one).
                while svc.rec.events and svc.target_system is not None:
                    level, text = svc.rec.events.popleft()
                    svc.say(text, Severity.WARNING if level >= logging.WARNING else Severity.NOTICE, logged=True)
            if now >= next_off:
                svc.write_time_offset()
                next_off = now + 1.0
            if fleet is not None:
                fleet.tick(now)  # estimate and health for the ground: never blocks (Zenoh DROP)
            sd.tick(now)
            svc.fault_watch.tick(now)
            if svc.ground is not None:
                svc.ground.tick(now)  # NAMED_VALUE_FLOAT, vision state, ground-station link upkeep
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 0.05 if link.reader_fd is not None else 0.002)
    finally:
        sd.stopping()
        if sd.sd.failures:
            svc.counters[Svc.SD_NOTIFY_FAILED] = sd.sd.failures
        link.detach()
        if svc.ground is not None:
            svc.ground.close()
        # Undeclare and close before the loop goes: an open callback subscriber otherwise hangs exit.
        if fleet is not None:
            fleet.close()
        if zsub is not None:
            with contextlib.suppress(Exception):
                zsub.undeclare()
        if zsession is not None:
            with contextlib.suppress(Exception):
                zsession.close()
        svc.loop = None
        log.info("stopping: %s", svc.summary())


def open_fleet(svc: CompanionService, session):
    """The fleet publisher (companion/onboard/fleet_publisher.py) on the service's Zenoh session, or None."""
    if session is None or not svc.cfg.fleet.enabled:
        return None
    from companion.onboard.fleet_publisher import FleetPublisher

    try:
        return FleetPublisher(session, svc.cfg, svc.counters, svc.report.snapshot, lambda: svc.nav.estimate())
    except Exception as e:  # zenoh.ZError: the service goes on without the fleet
        log.error("fleet publisher: %s; continuing without it", e)
        return None


def open_zenoh(svc: CompanionService):
    """The service's Zenoh session and its track subscriber, or (None, None) (counted, logged)."""
    from companion.adapters.zenoh_io import ZenohConfig, open_session, tracks_key

    z = svc.cfg.zenoh
    try:
        zc = ZenohConfig(  # shared memory off by default: [zenoh] shared_memory in config/companion.toml
            z.mode, list(z.listen), list(z.connect), z.multicast_scouting, shared_memory=z.shared_memory
        )
        session = open_session(zc)
    except ValueError as e:
        log.error("%s; continuing without camera tracks", e)
        svc.counters[Svc.ZENOH_OPEN_FAILED] += 1
        return None, None
    key = tracks_key(svc.cfg.vehicle)
    sub = session.declare_subscriber(key, lambda sample: svc.on_tracks_payload(sample.payload.to_bytes()))
    log.info(
        "zenoh: %s, listening %s, connecting %s, shared memory %s; tracks on %s",
        z.mode,
        z.listen,
        z.connect,
        "on" if z.shared_memory else "off",
        key,
    )
    return session, sub


def run_service(cfg: ServiceConfig, health_file: str | None = None, early_stop: threading.Event | None = None,
                early: EarlyLink | None = None, ground=None) -> int:  # fmt: skip
    """Open the link (or take ``early``'s, opened while the core loaded) and run until SIGINT/SIGTERM. Returns the
    exit status. ``health_file`` receives the final :meth:`CompanionService.health` as JSON; ``early_stop`` is a
    stop requested before the event loop's own signal handlers exist; ``ground`` the ground station already made
    (:func:`companion.onboard.gcs.make_ground_station`, before ``early``'s link)."""
    early_stop = early_stop or threading.Event()
    if early_stop.is_set():
        return 0
    if ground is None:
        from companion.onboard.gcs import make_ground_station

        try:
            ground = make_ground_station(cfg)  # persisted parameters onto cfg first: what runs is what is logged
        except ValueError as e:
            print(f"companion: error: {e}", file=sys.stderr, flush=True)
            return 2
    if early is not None:
        conn = early.conn
    else:
        try:
            conn = open_first_link(cfg)
        except ValueError as e:
            print(f"companion: error: {e}", file=sys.stderr, flush=True)
            return 2
    rec = None
    if cfg.recording.enabled:
        from companion.onboard.recording import Recorder, RecorderLogHandler

        try:
            rec = Recorder(cfg.recording, as_json(cfg))
        except OSError as e:
            print(f"companion: error: cannot record to {cfg.recording.directory}: {e.strerror}", file=sys.stderr)
            return 2
        logging.getLogger().addHandler(RecorderLogHandler(rec))
    svc = CompanionService(cfg, conn, rec)
    svc.ground = ground
    ground.bind(svc)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if early_stop.is_set():
            stop.set()
        await run(svc, stop, early)

    try:
        asyncio.run(main())
    finally:
        if health_file:
            import json

            with contextlib.suppress(OSError):
                Path(health_file).write_text(json.dumps(svc.health(), indent=2))
        with contextlib.suppress(Exception):
            svc.conn.close()
        if rec is not None:
            rec.close()
    return 0
