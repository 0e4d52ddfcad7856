"""`companion run`: the service between the autopilot and the navigation core.

One I/O owner per link (``companion.onboard.link.AutopilotLink``): the link's socket or serial port is read by a reader
callback on the event loop and written only from the loop. Every input is converted once
(``adapters.mavlink_ingest``) and fed to the pure :class:`~companion.nav.navigator.Navigator`; outputs are
produced on sensor time, so their rates hold at any simulation speed-up, and encoded by
``adapters.mavlink_out``. Bad input is counted and dropped. The health model is ``companion.onboard.health`` (names,
derived facts) and ``companion.onboard.health_report`` (the health file, the health line, systemd's STATUS=); the
asyncio main loop is ``companion.onboard.daemon``.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from companion.adapters.mavlink_dialect import mavlink
from companion.adapters.mavlink_ingest import IMU_MESSAGES, gps_fix
from companion.adapters.mavlink_out import IMU_MSG_IDS, MavlinkOut  # noqa: F401  (IMU_MSG_IDS: re-exported)
from companion.adapters.samples import IngestResult
from companion.adapters.tracks_codec import TrackDecodeError
from companion.nav import earth
from companion.nav.navigator import Navigator
from companion.nav.types import HEADING_SOURCES, AidStatus, TrackFrame
from companion.onboard.config import ServiceConfig
from companion.onboard.fault_watch import FaultWatch
from companion.onboard.health import HostRate, Nav, RateMeter, Severity, Svc, VisionActivity, nav_active, rx, tx
from companion.onboard.health_report import HealthReport
from companion.onboard.host_clock import HostClock
from companion.onboard.imu_choice import ImuChoice
from companion.onboard.link import AutopilotLink
from companion.onboard.outputs import OutputGate, heading_usable
from companion.onboard.reset_counter import ResetCounterStore
from companion.onboard.status import LimitedWarnings, StatusText
from companion.onboard.tracks_in import TRACK_GAP_S, TrackInput

log = logging.getLogger("companion")

HOST_RATE_WINDOW_S = 2.0  # the health rates: over this much host time, so they fall to 0 when a stream stops


class CompanionService:
    """Reads the autopilot, runs the navigator, writes estimates. See the module docstring."""

    TRACK_GAP_S = TRACK_GAP_S  # a longer silence of the camera worker is counted (tracks.gap) and announced
    OTHER_AUTOPILOT_AFTER_S = 5.0  # another system's autopilot HEARTBEAT is followed only after ours is this silent

    def __init__(self, cfg: ServiceConfig, conn=None, recorder=None, replay: bool = False) -> None:
        """``replay``: fed from a log, not a link (no host-clock bookkeeping; host-time decisions take the time
        recorded with each input, see :meth:`handle`)."""
        self.cfg = cfg
        self.rec = recorder  # companion.onboard.recording.Recorder, or None
        # False for a connection that drops what it is given unread (replay without --out): no outputs built
        self.mavlink_out: bool = getattr(conn, "mavlink_out", True)
        self.on_estimate = None  # optional callback(t_s, Estimate) at every VISION_POSITION_ESTIMATE epoch (replay)
        self.status_sink = None  # optional callback(AidStatus) for every aid-source record (replay)
        self._status_listeners: list[Callable[[AidStatus], None]] = []  # add_status_listener: the ground station
        self.ground = None  # companion.onboard.gcs.GroundStation (the daemon): ground station, parameters, commands
        # Host-clock bookkeeping per IMU sample (arrival times for latency, TIMESYNC and the IMU watchdog): off in
        # replay, where arrival is not flight time and nothing of it reaches the navigator.
        self.host_clock = not replay
        self.nav = Navigator(cfg.filter)
        self.counters: Counter[str] = Counter()
        self.link = AutopilotLink(cfg, conn, self.counters, self._received, self._on_link_lost, self._on_link_up)
        self.out = MavlinkOut(self._mav)
        self.say = StatusText(self.send, self._has_conn)
        self.imu = ImuChoice(cfg.imu, self.counters, self.say)  # which IMU message: companion/onboard/imu_choice.py
        self._rx_keys: dict[str, str] = {}  # message type → its counter name (not formatted per message)
        self.target_system: int | None = None
        self._target_hb_mono = -math.inf  # host monotonic time of the followed autopilot's last HEARTBEAT
        self.origin: tuple[float, float, float] | None = None  # lat_rad, lon_rad, alt_m
        self._origin_from_fix_after: float | None = None
        self.imu_rate = RateMeter()  # sensor time: the slow-IMU warning
        # Host time, for health: IMU samples and our outputs per second, falling to 0 when they stop
        self.rates = {k: HostRate(HOST_RATE_WINDOW_S) for k in ("imu", "ATTITUDE", "VISION_POSITION_ESTIMATE")}
        self.vision = VisionActivity(cfg.diagnostics.vision_lost_s)
        self.outputs = OutputGate(cfg.outputs, self, time.monotonic)  # companion/onboard/outputs.py
        self.last_imu_host = -math.inf  # host monotonic time of the last IMU sample [s]
        self.clock = HostClock()  # clock offset and latencies (live only)
        self._last_reset_counter = 0
        self._rate_warned = False
        self.zenoh_open = False  # the daemon's Zenoh session is open
        self.origin_jumps = 0  # origins adopted after the first (positions jump with the origin: reset_counter)
        self._warnings = LimitedWarnings(log)
        self.reset_counter = ResetCounterStore(cfg.state_directory, self.counters, self._warnings.warn, replay)
        if recorder is not None and not replay:  # read from the host: an input of the flight, recorded as one
            recorder.control_in({"op": "reset_counter_base", "value": self.reset_counter.base})
        self.tracks = TrackInput(
            cfg, self.counters, self._on_frame, self._filter_time, self.say, self._warnings.warn, recorder
        )
        self.report = HealthReport(self)
        self.fault_watch = FaultWatch(self, self.say)  # flags from the loop (companion/onboard/fault_watch.py)

    def _mav(self):  # bound methods, not lambdas: the fuzzers pickle a warmed-up service
        return self.link.conn.mav

    def _received(self, msg) -> None:  # looked up per message: a wrapped handle (the fuzzers' spy) is called
        self.handle(msg)

    def _has_conn(self) -> bool:
        return self.link.conn is not None

    @property
    def ingest(self):
        """The IMU adapter of the message chosen (``imu.ingest``)."""
        return self.imu.ingest

    @property
    def conn(self):
        """The autopilot connection (``link.conn``)."""
        return self.link.conn

    @property
    def loop(self):
        """The asyncio loop while companion.onboard.daemon runs the service (the link and the track input use it)."""
        return self.link.loop

    @loop.setter
    def loop(self, loop) -> None:
        self.link.loop = self.tracks.loop = loop

    @property
    def link_up(self) -> bool:
        return self.link.up

    def add_status_listener(self, listener: Callable[[AidStatus], None]) -> None:
        """``listener(AidStatus)`` for every aid-source record, after the recording and ``status_sink``."""
        if listener not in self._status_listeners:  # binding twice (a restored service) is binding once
            self._status_listeners.append(listener)

    # -- input ------------------------------------------------------------------------------------------
    def handle(self, msg, now_s: float | None = None) -> None:
        """Dispatch one received message (or BAD_DATA). ``now_s``: its host receive time [s, monotonic], the one
        clock reading that decisions on host time use (which autopilot to follow); live, read here and recorded
        with the frame, so that a replay passes the recorded value and decides alike."""
        c = self.counters
        now = time.monotonic() if now_s is None else now_s
        if self.rec is not None:
            self.rec.mavlink_in(bytes(msg.get_msgbuf()), round(now * 1e9), msg)
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            # pymavlink's reason tells a whole frame whose CRC fails ("invalid MAVLink CRC in msgID ...") from
            # bytes that are not a frame at all (bad prefix, length, flags, signature): line noise vs corruption
            crc = "invalid MAVLink CRC" in str(getattr(msg, "reason", ""))
            c[Svc.MAVLINK_BAD_CRC if crc else Svc.MAVLINK_BAD_DATA] += 1
            return
        self._count_rx(mtype)
        if self.ground is not None and self.ground.from_autopilot(msg):  # forwards it; True: a request for us
            return
        src = msg.get_srcSystem()
        if mtype == "HEARTBEAT":
            if msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.get_srcComponent() == 1:
                if self.target_system is not None and src != self.target_system:
                    # A second autopilot on the link (or a spoofed heartbeat): keep ours while it is heard; take
                    # the other only once ours has been silent for OTHER_AUTOPILOT_AFTER_S (a SYSID change).
                    if now - self._target_hb_mono < self.OTHER_AUTOPILOT_AFTER_S:
                        c[Svc.RX_OTHER_AUTOPILOT] += 1
                        return
                    log.warning("autopilot system %d silent; now following system %d", self.target_system, src)
                follow = getattr(self.conn, "follow", None)  # a udpin link: answer the address this came from
                if follow is not None and not follow(src):
                    c[Svc.LINK_HEARTBEAT_OTHER_ADDRESS] += 1  # our autopilot's id from a second address
                    return
                self._target_hb_mono = now
                first = self.target_system != src
                if first:
                    log.info("autopilot heard: system %d", src)
                self.target_system = src
                self.conn.mav.srcSystem = src  # we speak under the vehicle's system id
                changed = self.imu.on_heartbeat(msg.autopilot, first)
                if first or changed:  # ask at once: until then the autopilot streams at its own (often lower) rate
                    self.request_streams()
            return
        if self._other_system(src):
            return
        imu = self.imu
        ingest = imu.ingest
        if mtype == ingest.message:  # the bulk of the traffic first
            if not imu.seen:
                imu.ours_arrived()
            if ingest.accepts(msg):
                self.take("imu", ingest.convert(msg))
            return
        if mtype in IMU_MESSAGES:
            if imu.on_other(msg, mtype):
                self.request_streams()
            return
        if mtype == "TIMESYNC":
            if msg.tc1 == 0:  # a request
                # Our outputs are stamped on the autopilot's IMU clock, so answer on that clock: PX4 then finds a
                # zero offset and leaves our stamps as they are. Until IMU samples give the offset, no answer
                # (PX4 stamps by arrival meanwhile) rather than a host clock it would shift our stamps by.
                off = self.clock_offset_ns()
                tc1 = None if off is None else time.monotonic_ns() + off
                if tc1 is None or tc1 >= 2**63:  # tc1 is int64: a corrupt IMU time_usec (2^64 − 1) does not fit
                    c[Svc.TIMESYNC_NO_CLOCK] += 1
                else:
                    self.send(self.out.timesync(tc1, msg.ts1))
            return
        if mtype == "GPS_GLOBAL_ORIGIN":
            lat, lon, alt = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1e5 < alt < 1e5):
                c[Svc.ORIGIN_INVALID] += 1  # int32 degE7 reaches ±214°: a corrupt origin would move every position
                return
            self._adopt_origin(lat, lon, alt, "autopilot")
            return
        if mtype == "GPS_RAW_INT":
            self._on_gps(msg)
            return
        if mtype == "ATTITUDE" and self.nav.cfg.heading.from_prior and self.nav.filter is not None:
            self.nav.yaw_prior(self.nav.filter.time_s, float(msg.yaw))  # the autopilot's compass, opted in

    #: the message types :meth:`handle` acts on; every other one it only counts (and records, and forwards to a
    #: ground station); tests/test_replay_skip.py checks this against handle's source
    HANDLED = frozenset({"HEARTBEAT", *IMU_MESSAGES, "TIMESYNC", "GPS_GLOBAL_ORIGIN", "GPS_RAW_INT", "ATTITUDE"})

    def only_counts(self) -> bool:
        """True when a message of a type outside :data:`HANDLED` is only counted: nothing records or forwards
        it, so a reader may skip decoding it and call :meth:`count_unhandled` instead (replay)."""
        return self.rec is None and self.ground is None

    def count_unhandled(self, mtype: str, src: int) -> None:
        """What :meth:`handle` does with a valid message of type ``mtype`` (not in :data:`HANDLED`) from system
        ``src`` when :meth:`only_counts`: its counters, without the message decoded."""
        self._count_rx(mtype)
        self._other_system(src)

    def _count_rx(self, mtype: str) -> None:
        key = self._rx_keys.get(mtype)
        if key is None:
            if mtype.startswith("UNKNOWN_"):
                # An id outside the dialect (24 bits, and no CRC to fail without its crc_extra): one counter for
                # all of them, or line noise grows the counters and this cache without bound.
                key = Svc.RX_UNKNOWN
            else:
                key = self._rx_keys[mtype] = rx(mtype)
        self.counters[key] += 1

    def _other_system(self, src: int) -> bool:
        """A message from another system than the autopilot followed: counted, True (it is then ignored)."""
        if self.target_system is not None and src != self.target_system:
            self.counters[Svc.RX_OTHER_SYSTEM] += 1
            return True
        return False

    def take(self, source: str, res: IngestResult) -> None:
        """One converted input, ``source`` "imu" or "gps", from any adapter (MAVLink here, a DataFlash or ULog log
        in replay): a dropped one is counted as ``<source>.<reason>``, a sample goes to the filter. The one place
        where inputs are counted and taken, so that a log's replay decides as the flight did."""
        if res.sample is None:
            self.counters[f"{source}.{res.reason}"] += 1
        elif source == "imu":
            self.process_imu(res.sample)
        else:
            self.process_gps(res.sample)

    def process_imu(self, s) -> None:
        """One IMU sample in the core's type, already taken (:meth:`take`)."""
        host = self.host_clock
        if host:
            wall_ns = time.monotonic_ns()
            wall = wall_ns * 1e-9  # time.monotonic(), from the one clock reading
            self.last_imu_host = wall
            self.rates["imu"].add(wall)
            self.clock.sample(s.time_s, wall_ns, wall)
        self.imu_rate.add(s.time_s)
        advanced = self.nav.imu(s)
        self.drain_events()
        if advanced:
            if host:
                self.clock.arrived(s.time_s, wall)
            self.outputs.emit(s.time_s)

    def _on_gps(self, msg) -> None:
        g = self.cfg.gps
        self.take("gps", gps_fix(msg, self.nav.filter.time_s if self.nav.filter else None, g.epoch_delay_s, g.delay_s))

    def process_gps(self, fix) -> None:
        """One GPS fix in the core's type (see :meth:`process_imu`)."""
        self.nav.gps(fix)  # the navigator counts malformed fixes itself
        if self.origin is None and self.nav.initialized and math.isfinite(fix.lat_rad):
            # Give the autopilot's own origin 3 s (sensor time, so replay and speed-up behave alike).
            if self._origin_from_fix_after is None:
                self._origin_from_fix_after = fix.time_s + 3.0
            elif fix.time_s >= self._origin_from_fix_after:
                lat_deg, lon_deg = math.degrees(fix.lat_rad), math.degrees(fix.lon_rad)
                self._adopt_origin(lat_deg, lon_deg, fix.alt_m, "first fix")
                if self.target_system is not None:
                    self.send(self.out.set_origin(self.target_system, lat_deg, lon_deg, fix.alt_m, fix.time_s))
        self.drain_events()

    def _adopt_origin(self, lat_deg: float, lon_deg: float, alt_m: float, how: str) -> None:
        new = (math.radians(lat_deg), math.radians(lon_deg), alt_m)
        if self.origin is not None:
            # The autopilot echoes the origin we set, rounded to degE7 and mm: that is the same origin.
            if float(np.linalg.norm(earth.ned_offset(*new, *self.origin))) < 0.05:
                return
            self.origin_jumps += 1
        self.origin = new
        self.say(f"origin {lat_deg:.7f} {lon_deg:.7f} {alt_m:.1f} m ({how})")

    # -- camera tracks (companion/onboard/tracks_in.py) ---------------------------------------------------------
    def on_tracks_payload(self, payload: bytes) -> None:
        """The Zenoh callback (``TrackInput.on_payload``)."""
        self.tracks.on_payload(payload)

    def handle_tracks(self, payload: bytes, decoded: TrackFrame | TrackDecodeError | None = None) -> None:
        """One track message (``TrackInput.handle``); replay calls this with the recorded payload."""
        self.tracks.handle(payload, decoded)

    @property
    def last_track_t(self) -> float | None:
        return self.tracks.last_t

    def _on_frame(self, frame: TrackFrame) -> None:
        before = self.nav.counters[Nav.VISION_FUSED]
        self.nav.frame(frame)
        if self.nav.counters[Nav.VISION_FUSED] > before:
            self.clock.vision_fused(frame.time_s)
        self.drain_events()

    def _filter_time(self) -> float | None:
        f = self.nav.filter
        return None if f is None else f.time_s

    def clock_offset_ns(self) -> int | None:
        """Autopilot boot time − host monotonic time [ns] (``HostClock.offset_ns``)."""
        return self.clock.offset_ns()

    def write_time_offset(self) -> None:
        path = self.cfg.time_offset_file
        try:
            self.clock.write_offset(path)
        except OSError as e:
            self._warnings.warn("time_offset", "cannot write %s: %s", path, e)

    # -- output ---------------------------------------------------------------------------------------
    def heading_usable(self, est) -> bool:
        """The heading is good enough for the position outputs (``outputs.heading_usable``)."""
        return heading_usable(est, self.cfg.outputs.max_heading_sd_deg)

    def send(self, msg) -> None:
        if not self.link.up:
            self.counters[Svc.TX_LINK_DOWN] += 1
            if self.ground is not None:
                self.ground.own(msg)  # the ground station still hears us
            return
        try:
            self.conn.mav.send(msg)
            self.counters[tx(msg.get_type())] += 1
            if self.rec is not None:
                self.rec.mavlink_out(bytes(msg.get_msgbuf()), msg)
        except OSError as e:  # a vanished peer must not stop the pipeline
            self.counters[Svc.TX_ERROR] += 1
            log.debug("send failed: %s", e)
        if self.ground is not None:
            self.ground.own(msg)  # to the ground station too, at its rates

    def drain_events(self) -> None:
        while self.nav.statuses:
            st_ = self.nav.statuses.popleft()
            if self.rec is not None:
                self.rec.status(st_)
            if self.status_sink is not None:
                self.status_sink(st_)
            for listener in self._status_listeners:
                listener(st_)
        while self.nav.events:
            ev = self.nav.events.popleft()
            self.say(ev, Severity(ev.level))  # the navigator's level is MAV_SEVERITY's numbering
        f = self.nav.filter
        self.vision.update(self.nav.counters[Nav.VISION_FUSED], None if f is None else f.time_s)
        if self.nav.reset_counter != self._last_reset_counter:
            self._last_reset_counter = self.nav.reset_counter
            self.ingest.reset()
            self.outputs.reset()
            self.clock.reset()

    # -- periodic tasks ---------------------------------------------------------------------------------
    def healthy(self) -> bool:
        f = self.nav.filter
        return f is not None and f.healthy() and time.monotonic() - self.last_imu_host < self.cfg.imu.timeout_s

    def imu_silent_s(self, now: float) -> float | None:
        """Host seconds without an IMU sample beyond ``imu.timeout_s`` (the autopilot off or its link dead), else
        None. Before the first sample there is nothing to be silent about: None."""
        silent = now - self.last_imu_host
        return silent if math.isfinite(silent) and silent > self.cfg.imu.timeout_s else None

    def active(self) -> bool:
        """The STANDBY/ACTIVE decision (``health.nav_active``): a healthy filter whose heading is known, usable for
        the position outputs (:meth:`heading_usable`) and with σ below 5°."""
        est = self.nav.estimate() if self.healthy() else None
        usable = est is not None and self.heading_usable(est)
        return nav_active(usable, None if est is None else float(est.sd_euler_rad[2]))

    def heartbeat(self) -> None:
        """Our HEARTBEAT, from the moment the link is open, so that a ground station sees the component (and can
        read its parameters) on the ground: STANDBY until :meth:`active`, ACTIVE after. ``custom_mode`` is the
        heading's state, its index in HEADING_SOURCES (0 unknown: tilt only, 1 from_vision, 2 from_gsf, 3
        from_prior, 4 from_course). The outputs themselves stay gated on the filter (ATTITUDE) and on the heading
        (VISION_POSITION_ESTIMATE, ODOMETRY; ``outputs.OutputGate``)."""
        self.send(self.out.heartbeat(self.active(), HEADING_SOURCES.index(self.nav.heading.source)))

    def request_streams(self) -> None:
        if self.target_system is None:
            return
        cfg = self.cfg
        for m in self.out.stream_requests(
            self.target_system, self.ingest.message, cfg.imu.rate_hz, cfg.gps.rate_hz, self.origin is None
        ):
            self.send(m)

    def warn_slow_imu(self) -> None:
        """Once: the IMU arrives slower than the filter needs (we work with the rate that arrives)."""
        rate = self.imu_rate.rate()
        if rate and rate < self.cfg.imu.min_rate_hz and not self._rate_warned:
            self._rate_warned = True
            log.warning("IMU arrives at %.1f Hz, below %.1f Hz: working with it", rate, self.cfg.imu.min_rate_hz)

    # -- health (companion/onboard/health_report.py) ------------------------------------------------------------
    def health(self) -> dict:
        """Counters of every input and output, rates, latency and filter state, as plain data."""
        return self.report.health()

    def summary(self) -> str:
        """The periodic health line."""
        return self.report.summary(time.monotonic())

    def systemd_state(self, now: float) -> tuple[bool, bool, str]:
        return self.report.systemd_state(now)

    # -- the link (companion/onboard/link.py) -------------------------------------------------------------------
    def _on_link_lost(self, why: str) -> None:
        self.say(f"autopilot link lost ({why})", Severity.ERROR)  # to the ground station

    def _on_link_up(self, conn) -> None:
        self.attach(conn)
        self.say("autopilot link up again", Severity.NOTICE)

    def attach(self, conn) -> None:
        """Take a freshly opened connection (first open and every reopen): signing on it when configured."""
        self.link.attach(conn, self.target_system)
        if self.ground is not None:
            self.ground.attach_autopilot(conn)  # MAVLink signing on this link when configured
