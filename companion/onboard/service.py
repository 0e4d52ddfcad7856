"""`companion run`: the asyncio service between the autopilot and the navigation core.

One I/O owner per link: the link's socket or serial port is read by a reader callback on the event loop and
written only from the loop. Every input is converted once (``adapters.mavlink_ingest``) and fed to the pure
:class:`~companion.nav.navigator.Navigator`; outputs are produced on sensor time, so their rates hold at any
simulation speed-up. Bad input is counted and dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import signal
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np

from companion.adapters import tcpin
from companion.adapters.mavlink_ingest import IMU_AUTO, IMU_MESSAGES, ImuIngest, gps_fix, imu_time_s
from companion.adapters.mavlink_io import mavlink, open_link, udp_drops
from companion.adapters.tracks_codec import TrackDecodeError, decode_tracks
from companion.nav import earth, kernel
from companion.nav.navigator import Navigator
from companion.nav.types import TrackFrame
from companion.onboard.config import ServiceConfig, as_json
from companion.onboard.fault_watch import FaultWatch
from companion.onboard.gcs import event_severity, statustext_chunks

log = logging.getLogger("companion")

IMU_BY_AUTOPILOT = {mavlink.MAV_AUTOPILOT_PX4: "HIGHRES_IMU"}  # imu.message "auto"; any other autopilot: RAW_IMU
IMU_MSG_IDS = {
    "RAW_IMU": mavlink.MAVLINK_MSG_ID_RAW_IMU,
    "SCALED_IMU": mavlink.MAVLINK_MSG_ID_SCALED_IMU,
    "SCALED_IMU2": mavlink.MAVLINK_MSG_ID_SCALED_IMU2,
    "SCALED_IMU3": mavlink.MAVLINK_MSG_ID_SCALED_IMU3,
    "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
}


LATENCY_REF_DECAY = 10_000  # the latency reference forgets 1 ns per this many ns: 100 µs per second


class RateMeter:
    """Messages per second of sensor time over a sliding window."""

    def __init__(self, window: int = 200) -> None:
        self._t: deque[float] = deque(maxlen=window)
        self.add = self._t.append  # called per sample: the deque's own method, without a Python frame

    def rate(self) -> float:
        if len(self._t) < 2 or self._t[-1] <= self._t[0]:
            return 0.0
        return (len(self._t) - 1) / (self._t[-1] - self._t[0])


class CompanionService:
    """Reads the autopilot, runs the navigator, writes estimates. See the module docstring."""

    TRACK_GAP_S = 1.0  # a longer silence of the camera worker is counted (tracks.gap) and announced
    OTHER_AUTOPILOT_AFTER_S = 5.0  # another system's autopilot HEARTBEAT is followed only after ours is this silent
    # Another IMU message arriving for this long (its own sensor time, so replay decides alike) while ours never has:
    # imu.message "auto" takes it, a configured one is warned about.
    OTHER_IMU_AFTER_S = 3.0
    OTHER_IMU_MIN_MESSAGES = 10  # ... and at least this many of it

    def __init__(self, cfg: ServiceConfig, conn=None, recorder=None, replay: bool = False) -> None:
        """``replay``: fed from a log, not a link (no host-clock bookkeeping; host-time decisions take the time
        recorded with each input, see :meth:`handle`)."""
        self.cfg = cfg
        self.conn = conn
        self.rec = recorder  # companion.record.recording.Recorder, or None
        # False for a connection that drops what it is given unread (replay without --out): no outputs built
        self.mavlink_out: bool = getattr(conn, "mavlink_out", True)
        self.on_estimate = None  # optional callback(t_s, Estimate) at every VISION_POSITION_ESTIMATE epoch (replay)
        self.status_sink = None  # optional callback(AidStatus) for every aid-source record (replay)
        self.ground = None  # companion.onboard.gcs.GroundStation (the daemon): ground station, parameters, commands
        # Host-clock bookkeeping per IMU sample (arrival times for latency, TIMESYNC and the IMU watchdog): off in
        # replay, where arrival is not flight time and nothing of it reaches the navigator.
        self.host_clock = not replay
        self.nav = Navigator(cfg.filter)
        self.imu_auto = cfg.imu.message == IMU_AUTO
        # Until the autopilot's HEARTBEAT says otherwise, auto means ArduPilot's RAW_IMU.
        self.ingest = ImuIngest("RAW_IMU" if self.imu_auto else cfg.imu.message, cfg.imu.instance, cfg.imu.rate_hz)
        self.imu_chosen_by = "default" if self.imu_auto else "config"  # then "heartbeat" or "arrival"
        # Until our IMU message first arrives: other IMU message → its first sensor time (a message that arrived
        # and then stops is a stall, said by STATUS= and health, not a wrong choice)
        self._imu_seen = False
        self._other_imu: dict[str, tuple[float, int]] = {}  # (first sensor time, messages)
        self._imu_instead: str | None = None  # the IMU message warned about, arriving instead of the configured
        self.counters: Counter[str] = Counter()
        self._rx_keys: dict[str, str] = {}  # message type → its counter name (not formatted per message)
        self.target_system: int | None = None
        self._target_hb_mono = -math.inf  # host monotonic time of the followed autopilot's last HEARTBEAT
        self.origin: tuple[float, float, float] | None = None  # lat_rad, lon_rad, alt_m
        self._origin_from_fix_after: float | None = None
        self.imu_rate = RateMeter()
        self.out_rate = {"ATTITUDE": RateMeter(), "VISION_POSITION_ESTIMATE": RateMeter()}
        self._next_att = -math.inf
        self._next_vpe = -math.inf
        self._last_imu_wall = -math.inf
        self._imu_rx_wall: dict[int, float] = {}  # IMU time [µs] → host monotonic arrival [s], the last 512
        self._imu_rx_keys: deque[int] = deque()
        self.latency_ms: deque[float] = deque(maxlen=2000)  # sample time → output sent, queueing included
        self.processing_ms: deque[float] = deque(maxlen=2000)  # sample read → output sent
        # Latency reference: the largest (autopilot − host) clock offset of the IMU samples, i.e. the least delayed
        # arrival, forgetting 100 µs per second (more than any crystal drifts): (offset ns, host ns when set).
        self._lat_ref: tuple[int, int] = (-(2**63), 0)
        self._last_reset_counter = 0
        self._rate_warned = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reader_fd: int | None = None
        self._link_up = conn is not None
        # Latest-wins slot filled from the Zenoh thread: the payload and what decoding it there gave
        self._tracks_pending: tuple[bytes, TrackFrame | TrackDecodeError] | None = None
        self._last_track_t: float | None = None
        self._origin_jumps = 0
        self._tracks_scheduled = False
        self._warn_next: dict[str, float] = {}
        self._statustext_id = 0  # the id of the last chunked STATUSTEXT
        self.vision_latency_ms: deque[float] = deque(maxlen=500)
        self._offset_ns: deque[tuple[float, int]] = deque(maxlen=4096)  # (mono s, boot_ns − mono_ns)
        self.fault_watch = FaultWatch(self)  # flags from the loop (companion/onboard/fault_watch.py), not per sample

    # -- input ------------------------------------------------------------------------------------------
    def handle(self, msg, now_s: float | None = None) -> None:
        """Dispatch one received message (or BAD_DATA). ``now_s``: its host receive time [s, monotonic], the one
        clock reading that decisions on host time use (which autopilot to follow); live, read here and recorded
        with the frame, so that a replay passes the recorded value and decides alike."""
        c = self.counters
        now = time.monotonic() if now_s is None else now_s
        if self.rec is not None:
            self.rec.mavlink_in(bytes(msg.get_msgbuf()), round(now * 1e9))
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            # pymavlink's reason tells a whole frame whose CRC fails ("invalid MAVLink CRC in msgID ...") from
            # bytes that are not a frame at all (bad prefix, length, flags, signature): line noise vs corruption
            crc = "invalid MAVLink CRC" in str(getattr(msg, "reason", ""))
            c["mavlink.bad_crc" if crc else "mavlink.bad_data"] += 1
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
                        c["rx.other_autopilot"] += 1
                        return
                    log.warning("autopilot system %d silent; now following system %d", self.target_system, src)
                follow = getattr(self.conn, "follow", None)  # a udpin link: answer the address this came from
                if follow is not None and not follow(src):
                    c["link.heartbeat_other_address"] += 1  # our autopilot's id from a second address
                    return
                self._target_hb_mono = now
                first = self.target_system != src
                if first:
                    log.info("autopilot heard: system %d", src)
                self.target_system = src
                self.conn.mav.srcSystem = src  # we speak under the vehicle's system id
                changed = False
                if self.imu_auto and (first or self.imu_chosen_by == "default"):
                    changed = self._choose_imu(IMU_BY_AUTOPILOT.get(msg.autopilot, "RAW_IMU"), "heartbeat")
                if first or changed:  # ask at once: until then the autopilot streams at its own (often lower) rate
                    self.request_streams()
            return
        if self._other_system(src):
            return
        if mtype == self.ingest.message:  # the bulk of the traffic first
            if not self._imu_seen:
                self._imu_seen = True
                self._other_imu.clear()
                self._imu_instead = None
            if self.ingest.accepts(msg):
                self._on_imu(msg)
            return
        if mtype in IMU_MESSAGES:
            self._on_other_imu(msg, mtype)
            return
        if mtype == "TIMESYNC":
            if msg.tc1 == 0:  # a request
                # Our outputs are stamped on the autopilot's IMU clock, so answer on that clock: PX4 then finds a
                # zero offset and leaves our stamps as they are. Until IMU samples give the offset, no answer
                # (PX4 stamps by arrival meanwhile) rather than a host clock it would shift our stamps by.
                off = self.clock_offset_ns()
                tc1 = None if off is None else time.monotonic_ns() + off
                if tc1 is None or tc1 >= 2**63:  # tc1 is int64: a corrupt IMU time_usec (2^64 − 1) does not fit
                    c["timesync.no_clock"] += 1
                else:
                    self._send(self.conn.mav.timesync_encode(tc1, msg.ts1))
            return
        if mtype == "GPS_GLOBAL_ORIGIN":
            lat, lon, alt = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1e5 < alt < 1e5):
                c["origin.invalid"] += 1  # int32 degE7 reaches ±214°: a corrupt origin would move every position
                return
            self._adopt_origin(lat, lon, alt, "autopilot")
            return
        if mtype == "GPS_RAW_INT":
            self._on_gps(msg)

    #: the message types :meth:`handle` acts on; every other one it only counts (and records, and forwards to a
    #: ground station); tests/test_recording_replay.py checks this against handle's source
    HANDLED = frozenset({"HEARTBEAT", *IMU_MESSAGES, "TIMESYNC", "GPS_GLOBAL_ORIGIN", "GPS_RAW_INT"})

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
                key = "rx.unknown"
            else:
                key = self._rx_keys[mtype] = f"rx.{mtype}"
        self.counters[key] += 1

    def _other_system(self, src: int) -> bool:
        """A message from another system than the autopilot followed: counted, True (it is then ignored)."""
        if self.target_system is not None and src != self.target_system:
            self.counters["rx.other_system"] += 1
            return True
        return False

    def _choose_imu(self, message: str, why: str) -> bool:
        """imu.message "auto": take ``message`` from now on; True if that is a change."""
        self.imu_chosen_by = why
        old = self.ingest.message
        if message == old:
            return False
        self.ingest = ImuIngest(message, self.cfg.imu.instance, self.cfg.imu.rate_hz)
        self._imu_seen = False
        self._other_imu.clear()
        self.counters["imu.message_changes"] += 1
        log.info("IMU message %s (from the %s), was %s", message, why, old)
        self._statustext(f"IMU {message} ({why})", mavlink.MAV_SEVERITY_NOTICE, logged=True)
        return True

    def _on_other_imu(self, msg, mtype: str) -> None:
        """An IMU message that is not ours: after OTHER_IMU_AFTER_S of it without ours ever, take it (auto) or warn."""
        if self._imu_seen:
            return
        t = imu_time_s(msg)
        first, n = self._other_imu.get(mtype, (t, 0))
        if t < first:  # its clock went back (a reboot): count from here
            first, n = t, 0
        self._other_imu[mtype] = (first, n + 1)
        # A stream, not one message with a corrupt time far ahead
        if t - first < self.OTHER_IMU_AFTER_S or n < self.OTHER_IMU_MIN_MESSAGES:
            return
        ours = self.ingest.message
        if self.imu_auto:
            if self._choose_imu(mtype, "arrival"):
                self.request_streams()
        elif self._imu_instead is None:
            self._imu_instead = mtype
            self.counters["imu.configured_absent"] += 1
            log.warning(
                "imu.message %s does not arrive while %s does (%.0f s): nothing to navigate with; set imu.message "
                '= "%s" or "auto"',
                ours,
                mtype,
                t - first,
                mtype,
            )
            self._statustext(f"no {ours}, {mtype} arrives", mavlink.MAV_SEVERITY_WARNING, logged=True)

    def _on_imu(self, msg) -> None:
        res = self.ingest.convert(msg)
        if res.sample is None:
            self.counters[f"imu.{res.reason}"] += 1
            return
        self.process_imu(res.sample)

    def process_imu(self, s) -> None:
        """One IMU sample in the core's type: from MAVLink here, from a DataFlash log in replay."""
        host = self.host_clock
        if host:
            wall_ns = time.monotonic_ns()
            wall = wall_ns * 1e-9  # time.monotonic(), from the one clock reading
            self._last_imu_wall = wall
            off = round(s.time_s * 1e9) - wall_ns
            self._offset_ns.append((wall, off))
            ref, ref_ns = self._lat_ref
            if off >= ref - (wall_ns - ref_ns) // LATENCY_REF_DECAY:
                self._lat_ref = (off, wall_ns)
        self.imu_rate.add(s.time_s)
        advanced = self.nav.imu(s)
        self._drain_events()
        if advanced:
            if host:
                key = round(s.time_s * 1e6)
                self._imu_rx_wall[key] = wall
                keys = self._imu_rx_keys
                keys.append(key)
                if len(keys) > 512:  # oldest first (popping a dict's first key rescans its deleted slots)
                    self._imu_rx_wall.pop(keys.popleft(), None)
            self._emit(s.time_s)

    def _on_gps(self, msg) -> None:
        res = gps_fix(msg, self.nav.filter.time_s if self.nav.filter else None, self.cfg.gps.epoch_delay_s)
        if res.reason != "ok":
            self.counters[f"gps.{res.reason}"] += 1
            return
        self.process_gps(res.sample)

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
                    self._send(
                        self.conn.mav.set_gps_global_origin_encode(
                            self.target_system,
                            round(lat_deg * 1e7),
                            round(lon_deg * 1e7),
                            round(fix.alt_m * 1e3),
                            round(fix.time_s * 1e6),
                        )
                    )
        self._drain_events()

    def _adopt_origin(self, lat_deg: float, lon_deg: float, alt_m: float, how: str) -> None:
        new = (math.radians(lat_deg), math.radians(lon_deg), alt_m)
        if self.origin is not None:
            # The autopilot echoes the origin we set, rounded to degE7 and mm: that is the same origin.
            if float(np.linalg.norm(earth.ned_offset(*new, *self.origin))) < 0.05:
                return
            self._origin_jumps += 1  # positions jump with the origin: consumers see it in reset_counter
        self.origin = new
        self._statustext(f"origin {lat_deg:.7f} {lon_deg:.7f} {alt_m:.1f} m ({how})")

    # -- camera tracks (from the Zenoh thread) ------------------------------------------------------------
    def on_tracks_payload(self, payload: bytes) -> None:
        """Zenoh callback: decodes here, off the loop (bounded by ``max_tracks``, an oversized payload refused by
        its size unparsed), and hands the result to the loop (latest wins). No Zenoh calls."""
        loop = self._loop
        if loop is None:
            return
        decoded = self._decode_tracks(payload)
        superseded = self._tracks_pending is not None
        self._tracks_pending = (payload, decoded)
        if superseded:
            self.counters["tracks.superseded"] += 1
        if not self._tracks_scheduled:
            self._tracks_scheduled = True
            with contextlib.suppress(RuntimeError):  # loop closing
                loop.call_soon_threadsafe(self._drain_tracks)

    def _decode_tracks(self, payload: bytes) -> TrackFrame | TrackDecodeError:
        try:
            return decode_tracks(payload, self.cfg.max_tracks)
        except TrackDecodeError as e:
            return e

    def _drain_tracks(self) -> None:
        self._tracks_scheduled = False
        pending, self._tracks_pending = self._tracks_pending, None
        if pending is not None:
            self.handle_tracks(*pending)

    def handle_tracks(self, payload: bytes, decoded: TrackFrame | TrackDecodeError | None = None) -> None:
        """One track message; ``decoded``: what the Zenoh thread made of it (None: decoded here, as in replay)."""
        c = self.counters
        c["tracks.received"] += 1
        if decoded is None:
            decoded = self._decode_tracks(payload)
        # Not recorded when oversized: megabytes a message, and a replay would drop it the same way.
        if self.rec is not None and not (isinstance(decoded, TrackDecodeError) and decoded.reason == "too_many"):
            self.rec.tracks_in(payload)
        if isinstance(decoded, TrackDecodeError):
            c[f"tracks.{decoded.reason}"] += 1
            self._warn_limited(f"tracks.{decoded.reason}", "dropped a track message: %s", decoded.reason)
            return
        frame = decoded
        f = self.nav.filter
        if f is not None and abs(frame.time_s - f.time_s) > self.cfg.max_track_age_s:
            c["tracks.time_far"] += 1
            self._warn_limited(
                "tracks.time_far", "dropped tracks stamped %.2f s from IMU time", frame.time_s - f.time_s
            )
            return
        last = self._last_track_t
        if last is not None and frame.time_s - last > self.TRACK_GAP_S:
            c["tracks.gap"] += 1
            self._statustext(f"camera tracks resumed after {frame.time_s - last:.1f} s")
        self._last_track_t = frame.time_s if last is None else max(last, frame.time_s)
        before = self.nav.counters["vision.fused"]
        self.nav.frame(frame)
        if self.nav.counters["vision.fused"] > before:
            rx = self._imu_rx_wall.get(round(frame.time_s * 1e6))
            if rx is not None:
                self.vision_latency_ms.append((time.monotonic() - rx) * 1e3)
        self._drain_events()

    def _warn_limited(self, key: str, fmt: str, *args) -> None:
        now = time.monotonic()
        if now >= self._warn_next.get(key, 0.0):
            self._warn_next[key] = now + 10.0
            log.warning(fmt + " (further ones counted, reported every 10 s)", *args)

    def clock_offset_ns(self) -> int | None:
        """Autopilot boot time − host monotonic time [ns], from IMU arrivals over the last 10 s.

        Each arrival is later than the sample by the link and scheduling latency, so the largest value is the
        least-delayed one: the estimate is biased low by the minimum latency (≈ 0.3 ms on loopback)."""
        if not self._offset_ns:
            return None
        now = time.monotonic()
        recent = [o for t, o in self._offset_ns if now - t < 10.0]
        return max(recent) if recent else None

    def write_time_offset(self) -> None:
        path = self.cfg.time_offset_file
        off = self.clock_offset_ns()
        if not path or off is None:
            return
        import json
        import os

        tmp = f"{path}.tmp"
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(tmp).write_text(
                json.dumps({"offset_ns": off, "updated_mono_ns": time.monotonic_ns(), "source": "IMU"})
            )
            os.replace(tmp, path)  # readers never see a half-written file
        except OSError as e:
            self._warn_limited("time_offset", "cannot write %s: %s", path, e)

    # -- output -----------------------------------------------------------------------------------------
    def _emit(self, t: float) -> None:
        if not self.mavlink_out:
            # Nobody reads the MAVLink outputs (a replay without --out): only the estimate at their epochs.
            if t >= self._next_vpe and self.on_estimate is not None and (est := self.nav.estimate()) is not None:
                hz = self.cfg.outputs.vision_position_hz
                self._next_vpe = max(self._next_vpe + 1.0 / hz, t - 0.5 / hz)
                self.on_estimate(t, est)
            return
        out = self.cfg.outputs
        if t < self._next_att and t < self._next_vpe:
            return
        mav = self.conn.mav
        if t >= self._next_att:
            att = self.nav.attitude()
            if att is None:
                return
            self._next_att = max(self._next_att + 1.0 / out.attitude_hz, t - 0.5 / out.attitude_hz)
            (r, p, y), w = att
            self._send(mav.attitude_encode(round(t * 1e3) & 0xFFFFFFFF, r, p, y, w[0], w[1], w[2]))
            self.out_rate["ATTITUDE"].add(t)
            self._latency(t)
        if t < self._next_vpe:
            return
        est = self.nav.estimate()
        if est is None:
            return
        self._next_vpe = max(self._next_vpe + 1.0 / out.vision_position_hz, t - 0.5 / out.vision_position_hz)
        if self.on_estimate is not None:
            self.on_estimate(t, est)
        if self.origin is not None:
            ned = earth.geodetic_to_ned(est.lat_rad, est.lon_rad, est.alt_m, *self.origin)
            r, p, y = est.euler_rad.tolist()
            sp, se = est.sd_pos_n_m**2, est.sd_euler_rad**2
            cov = [0.0] * 21
            cov[0], cov[6], cov[11], cov[15], cov[18], cov[20] = (*sp.tolist(), *se.tolist())
            usec = round(t * 1e6)
            rc = (est.reset_counter + self._origin_jumps) & 0xFF
            self._send(mav.vision_position_estimate_encode(usec, *ned.tolist(), r, p, y, cov, rc))
            sv = (est.sd_vel_n_mps**2).tolist()
            vcov = [sv[0], 0.0, 0.0, 0.0, sv[1], 0.0, 0.0, 0.0, sv[2]]
            self._send(mav.vision_speed_estimate_encode(usec, *est.vel_n_mps.tolist(), vcov, rc))
            if out.odometry:
                self._send_odometry(est, ned, usec, rc)
            self.out_rate["VISION_POSITION_ESTIMATE"].add(t)
            if self.rec is not None:
                self.rec.estimate(t, est, ned)

    def _send_odometry(self, est, ned, usec: int, rc: int) -> None:
        from companion.nav.rotation import dcm_to_quat

        # ArduPilot accepts only frame LOCAL_FRD with child BODY_FRD; PX4 wants estimator_type VIO, never GPS_INS.
        q = dcm_to_quat(est.C_b_n).tolist()
        v_b = (est.C_b_n.T @ est.vel_n_mps).tolist()
        w = est.omega_b_rps.tolist()
        nan21 = [float("nan")] * 21
        self._send(
            self.conn.mav.odometry_encode(
                usec,
                mavlink.MAV_FRAME_LOCAL_FRD,
                mavlink.MAV_FRAME_BODY_FRD,
                *ned.tolist(),
                q,
                *v_b,
                *w,
                nan21,
                nan21,
                rc,
                mavlink.MAV_ESTIMATOR_TYPE_VIO,
                0,
            )
        )

    def _latency(self, t: float) -> None:
        """Sample time → now on the host clock, through the least-delayed arrival's clock offset: time a sample
        waited in the socket (a service that falls behind its input) counts, as it does for the autopilot."""
        ref, ref_ns = self._lat_ref
        if not self.host_clock or ref_ns == 0:  # replay, or no sample since a reset
            return
        now_ns = time.monotonic_ns()
        self.latency_ms.append((now_ns + ref - (now_ns - ref_ns) // LATENCY_REF_DECAY - round(t * 1e9)) * 1e-6)
        rx = self._imu_rx_wall.get(round(t * 1e6))
        if rx is not None:
            self.processing_ms.append((now_ns * 1e-9 - rx) * 1e3)

    def _send(self, msg) -> None:
        if not self._link_up:
            self.counters["tx.link_down"] += 1
            if self.ground is not None:
                self.ground.own(msg)  # the ground station still hears us
            return
        try:
            self.conn.mav.send(msg)
            self.counters[f"tx.{msg.get_type()}"] += 1
            if self.rec is not None:
                self.rec.mavlink_out(bytes(msg.get_msgbuf()))
        except OSError as e:  # a vanished peer must not stop the pipeline
            self.counters["tx.error"] += 1
            log.debug("send failed: %s", e)
        if self.ground is not None:
            self.ground.own(msg)  # to the ground station too, at its rates

    def _statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO, logged: bool = False) -> None:
        if not logged:
            log.info("%s", text)
        if self.conn is not None:
            self._statustext_id = self._statustext_id % 0xFFFF + 1  # 1..65535: 0 means "not chunked"
            for m in statustext_chunks("companion: " + text, severity, self._statustext_id):
                self._send(m)

    def _drain_events(self) -> None:
        while self.nav.statuses:
            st_ = self.nav.statuses.popleft()
            if self.rec is not None:
                self.rec.status(st_)
            if self.status_sink is not None:
                self.status_sink(st_)
        while self.nav.events:
            ev = self.nav.events.popleft()
            self._statustext(ev, event_severity(ev))
        if self.nav.reset_counter != self._last_reset_counter:
            self._last_reset_counter = self.nav.reset_counter
            self.ingest.reset()
            self._next_att = self._next_vpe = -math.inf
            self._lat_ref = (-(2**63), 0)  # a reboot's clock: the old offset would read as minutes of latency

    # -- periodic tasks ---------------------------------------------------------------------------------
    def healthy(self) -> bool:
        f = self.nav.filter
        return f is not None and f.healthy() and time.monotonic() - self._last_imu_wall < self.cfg.imu.timeout_s

    def imu_silent_s(self, now: float) -> float | None:
        """Host seconds without an IMU sample beyond ``imu.timeout_s`` (the autopilot off or its link dead), else
        None. Before the first sample there is nothing to be silent about: None."""
        silent = now - self._last_imu_wall
        return silent if math.isfinite(silent) and silent > self.cfg.imu.timeout_s else None

    def systemd_state(self, now: float) -> tuple[bool, bool, str]:
        """(ready, healthy, status) for systemd (``adapters.sdnotify.SystemdReporter``). Ready once the autopilot
        was heard and the Zenoh session is open (or Zenoh is off). Healthy (WATCHDOG=1) means this loop runs and
        its state is sound (finite filter): a silent autopilot (battery swap, cable out) is a state that STATUS=
        names, not a reason for systemd to kill and restart the service, which would not bring the IMU back."""
        link = "" if self._link_up else f", link {self.cfg.link.url} lost, reconnecting"
        if self.target_system is None:
            return False, True, f"waiting for autopilot on {self.cfg.link.url}{link}"
        if self.cfg.zenoh.enabled and not getattr(self, "_zenoh_open", False):
            return False, False, "Zenoh session not open (see the log)"
        ours = self.ingest.message
        if self._imu_instead is not None:
            ours += f" ({self._imu_instead} arrives instead: see imu.message)"
        if not math.isfinite(now - self._last_imu_wall):
            return True, True, f"autopilot heard, waiting for {ours}{link}"
        silent = self.imu_silent_s(now)
        if silent is not None:
            return True, True, f"no IMU for {silent:.0f} s: autopilot off? (no {ours}){link}"
        f = self.nav.filter
        if f is None:
            return True, True, f"aligning: waiting for a GPS fix and {self.nav.cfg.init.min_speed_mps:g} m/s"
        if not f.healthy():
            return True, False, "filter state not finite"
        vision = "off"
        if self.nav.cfg.vision.enabled:
            last = self._last_track_t
            vision = "on" if last is not None and f.time_s - last <= self.TRACK_GAP_S else "no tracks"
        est = self.nav.estimate()
        sd = f", heading σ {math.degrees(float(est.sd_euler_rad[2])):.2f}°" if est is not None else ""
        return True, True, f"navigating, vision {vision}{sd}"

    def heartbeat(self) -> None:
        """Our HEARTBEAT, from the moment the link is open, so that a ground station sees the component (and can
        read its parameters) on the ground: STANDBY until the filter is usable (healthy, heading σ < 5°), ACTIVE
        after. The outputs themselves stay gated on the filter (ATTITUDE, VISION_POSITION_ESTIMATE)."""
        est = self.nav.estimate() if self.healthy() else None
        usable = est is not None and float(est.sd_euler_rad[2]) < math.radians(5.0)
        status = mavlink.MAV_STATE_ACTIVE if usable else mavlink.MAV_STATE_STANDBY
        self._send(
            self.conn.mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, status
            )
        )

    def request_streams(self) -> None:
        if self.target_system is None:
            return
        mav = self.conn.mav
        for msg_id, rate in (
            (IMU_MSG_IDS[self.ingest.message], self.cfg.imu.rate_hz),
            (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, self.cfg.gps.rate_hz),
        ):
            self._send(
                mav.command_long_encode(
                    self.target_system, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / rate, 0, 0, 0, 0, 0
                )
            )
        if self.origin is None:
            self._send(
                mav.command_long_encode(
                    self.target_system,
                    1,
                    mavlink.MAV_CMD_REQUEST_MESSAGE,
                    0,
                    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            )

    def warn_slow_imu(self) -> None:
        """Once: the IMU arrives slower than the filter needs (we work with the rate that arrives)."""
        rate = self.imu_rate.rate()
        if rate and rate < self.cfg.imu.min_rate_hz and not self._rate_warned:
            self._rate_warned = True
            log.warning("IMU arrives at %.1f Hz, below %.1f Hz: working with it", rate, self.cfg.imu.min_rate_hz)

    def health(self) -> dict:
        """Counters of every input and output, rates, latency and filter state, as plain data."""
        lat = np.array(self.latency_ms) if self.latency_ms else None
        est = self.nav.estimate()
        return {
            "service": dict(self.counters),
            "navigator": dict(self.nav.counters),
            "imu_rate_hz": self.imu_rate.rate(),
            "imu_message": {"name": self.ingest.message, "chosen_by": self.imu_chosen_by},
            "output_rates_hz": {k: v.rate() for k, v in self.out_rate.items()},
            "latency_ms": None
            if lat is None
            else {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99))},
            "processing_ms": None
            if not self.processing_ms
            else {
                "median": float(np.median(self.processing_ms)),
                "p99": float(np.percentile(self.processing_ms, 99)),
            },
            "reset_counter": self.nav.reset_counter,
            "kernel": kernel.STATUS,  # "numba <version>", or "python: <why the compiled one is not in use>"
            "initialized": self.nav.initialized,
            "healthy": self.healthy(),
            # Host seconds the IMU has been silent beyond imu.timeout_s (autopilot off?), else None
            "imu_silent_s": self.imu_silent_s(time.monotonic()) if self.host_clock else None,
            "sd_yaw_deg": None if est is None else math.degrees(float(est.sd_euler_rad[2])),
            "vision_latency_ms": None
            if not self.vision_latency_ms
            else {
                "median": float(np.median(self.vision_latency_ms)),
                "p99": float(np.percentile(self.vision_latency_ms, 99)),
            },
            "aid_sources": {
                k: {"time_s": v.time_s, "fused": v.fused, "reason": v.reason, "test_ratio": v.test_ratio}
                for k, v in self.nav.last_status.items()
            },
            "link": self.link_health(),
            "recording": None if self.rec is None else self.rec.state(),
            # Sizes of the buffers that live as long as the process (each capped in code; bench/soak.py checks them).
            "queues": {
                "nav.pending": len(self.nav._pending),
                "nav.statuses": len(self.nav.statuses),
                "nav.events": len(self.nav.events),
                "imu_rx_wall": len(self._imu_rx_wall),
                "clock_offsets": len(self._offset_ns),
                "latency_ms": len(self.latency_ms),
                "processing_ms": len(self.processing_ms),
                "vision_latency_ms": len(self.vision_latency_ms),
                "counter_names": len(self.counters) + len(self.nav.counters),
            },
        }

    def link_health(self) -> dict:
        """The autopilot link: up or not, and on UDP the receive buffer the kernel granted (bytes, as getsockopt
        reports it) against the one asked for, and the datagrams it dropped because that buffer was full; on udpin
        the address answered and what came from elsewhere (``AutopilotUdp.peer_health``)."""
        rcvbuf = getattr(self.conn, "rcvbuf", None)
        out: dict = {"url": self.cfg.link.url, "up": self._link_up}
        if rcvbuf is not None:
            drops = udp_drops(self.conn.port) if self._link_up else None
            out |= {"rcvbuf_bytes": rcvbuf["granted"], "rcvbuf_requested_bytes": rcvbuf["requested"]}
            out |= {"rcvbuf_capped": rcvbuf["capped"], "udp_drops": drops}
        if hasattr(self.conn, "peer_health"):
            out |= self.conn.peer_health()
        return out

    def summary(self) -> str:
        nc = self.nav.counters
        c = self.counters
        est = self.nav.estimate()
        lat = f"{np.median(self.latency_ms):.1f}ms" if self.latency_ms else "-"
        dropped = sum(v for k, v in nc.items() if k.startswith("imu.") and k != "imu.received")
        parts = [
            f"imu {self.imu_rate.rate():.0f}Hz rx {nc['imu.received']} drop {dropped + c['imu.absurd']}",
            f"gps fused {nc['gps_pos.fused']} rej {nc['gps_pos.gated'] + nc['gps.no_3d_fix']}",
            f"bad {c['mavlink.bad_data']}+{c['mavlink.bad_crc']} crc",
            f"att {self.out_rate['ATTITUDE'].rate():.0f}Hz",
            f"vpe {self.out_rate['VISION_POSITION_ESTIMATE'].rate():.0f}Hz",
            f"latency {lat}",
            f"resets {self.nav.reset_counter}",
            f"tracks {c['tracks.received']} vision fused {nc['vision.fused']}",
        ]
        if est is not None:
            parts.append(f"yaw {math.degrees(est.euler_rad[2]):.1f}±{math.degrees(est.sd_euler_rad[2]):.2f}°")
        tr = " ".join(
            f"{k} {v.test_ratio:.2f}" for k, v in sorted(self.nav.last_status.items()) if v.test_ratio == v.test_ratio
        )
        if tr:
            parts.append("test ratio " + tr)
        return " | ".join(parts)

    # -- the loop ---------------------------------------------------------------------------------------
    def _read_available(self) -> None:
        for _ in range(1000):  # bounded: never starve the loop
            if not self._link_up:
                return
            try:
                msg = self.conn.recv_msg()
            except OSError as e:  # serial device gone, socket error
                self._link_lost(str(e))
                return
            except Exception as e:  # pymavlink raises on some corrupt input; count it and go on
                self.counters["mavlink.parse_error"] += 1
                log.debug("parse error: %s", e)
                continue
            if msg is None:
                return
            self.handle(msg)

    # -- link ownership ---------------------------------------------------------------------------------
    def _attach(self, conn) -> None:
        """Take a freshly opened connection: watch its descriptor and learn of EOF/resets ourselves."""
        self.conn = conn
        self._link_up = True
        conn.mav.srcSystem = self.target_system or conn.mav.srcSystem
        # pymavlink reports a closed TCP peer through these hooks; by default they would try to reconnect
        # inside recv (blocking). Here they only mark the link down; the loop reopens it.
        conn.handle_eof = lambda: self._link_lost("EOF")
        conn.handle_disconnect = lambda: self._link_lost("connection reset")
        self._reader_fd = None
        fd = getattr(conn, "fd", None)
        if self._loop is not None and isinstance(fd, int) and fd >= 0:
            with contextlib.suppress(OSError, ValueError, NotImplementedError):
                self._loop.add_reader(fd, self._read_available)
                self._reader_fd = fd
        if self.ground is not None:
            self.ground.attach_autopilot(conn)  # MAVLink signing on this link when configured

    def _rewatch(self) -> None:
        """Watch the link's current descriptor (tcpin: the accepted client's, not the listening socket's)."""
        self._detach()
        fd = getattr(self.conn, "fd", None)
        if self._loop is not None and isinstance(fd, int) and fd >= 0:
            with contextlib.suppress(OSError, ValueError, NotImplementedError):
                self._loop.add_reader(fd, self._read_available)
                self._reader_fd = fd

    def _detach(self) -> None:
        if self._reader_fd is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._reader_fd)
        self._reader_fd = None

    def _link_lost(self, why: str) -> None:
        if not self._link_up:
            return
        self._link_up = False
        self.counters["link.lost"] += 1
        log.warning("link %s lost (%s); reconnecting", self.cfg.link.url, why)
        self._detach()
        with contextlib.suppress(Exception):
            self.conn.close()
        self._statustext(f"autopilot link lost ({why})", mavlink.MAV_SEVERITY_ERROR)  # to the ground station

    def _try_reopen(self) -> None:
        try:
            conn = open_autopilot_link(self.cfg)
        except ValueError as e:
            self.counters["link.reopen_failed"] += 1
            log.debug("%s", e)
            return
        self._attach(conn)
        self.counters["link.reopened"] += 1
        log.info("link %s up again", self.cfg.link.url)
        self._statustext("autopilot link up again", mavlink.MAV_SEVERITY_NOTICE)

    async def run(self, stop: asyncio.Event) -> None:
        self._loop = asyncio.get_running_loop()
        cfg = self.cfg
        log.info("configuration: %s", as_json(cfg))
        log.info("per-sample kernel: %s", kernel.STATUS)
        if self.conn is not None:
            self._attach(self.conn)
        if self.ground is not None:
            self.ground.start(self._loop)
        zsession = zsub = None
        if cfg.zenoh.enabled:
            zsession, zsub = self._open_zenoh()
        self._zenoh_open = zsession is not None
        fleet = self._open_fleet(zsession)
        from companion.adapters.sdnotify import SdNotify, SystemdReporter

        sd = SystemdReporter(SdNotify(), self.systemd_state)  # no-op unless started by systemd (Type=notify)
        next_hb = next_req = next_sum = next_reopen = next_off = time.monotonic()
        try:
            while not stop.is_set():
                now = time.monotonic()
                if not self._link_up:
                    if now >= next_reopen:
                        self._try_reopen()
                        next_reopen = now + 1.0
                elif self._reader_fd is None:
                    self._read_available()
                elif tcpin.client_closed(self.conn):  # a tcpin link's client left: listen afresh (reopen)
                    self._link_lost("EOF")
                elif self.conn.fd != self._reader_fd:  # a tcpin link accepted its client: pymavlink swapped fd
                    self._rewatch()
                if self._link_up and now >= next_hb:
                    self.heartbeat()
                    next_hb = now + 1.0 / cfg.outputs.heartbeat_hz
                if self._link_up and now >= next_req:
                    self.request_streams()
                    self.warn_slow_imu()
                    next_req = now + (1.0 if self.target_system is None else cfg.request_interval_s)
                if now >= next_sum:
                    log.info("%s", self.summary())
                    if self.rec is not None:
                        self.rec.health(self.health())
                    next_sum = now + cfg.summary_interval_s
                if self.rec is not None:
                    self.rec.tick()  # never raises: a write error stops the recording, not the service
                    # A write error or the recovery from one, logged by the recorder; held until an autopilot is
                    # heard (a full disk at start is found before: a STATUSTEXT then would reach no one).
                    while self.rec.events and self.target_system is not None:
                        level, text = self.rec.events.popleft()
                        sev = mavlink.MAV_SEVERITY_WARNING if level >= logging.WARNING else mavlink.MAV_SEVERITY_NOTICE
                        self._statustext(text, sev, logged=True)
                if now >= next_off:
                    self.write_time_offset()
                    next_off = now + 1.0
                if fleet is not None:
                    fleet.tick(now)  # estimate and health for the ground: never blocks (Zenoh DROP)
                sd.tick(now)
                self.fault_watch.tick(now)
                if self.ground is not None:
                    self.ground.tick(now)  # NAMED_VALUE_FLOAT, vision state, ground-station link upkeep
                # The reader callback does the work; this loop wakes for periodic tasks (and polls links
                # without a file descriptor).
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), 0.05 if self._reader_fd is not None else 0.002)
        finally:
            sd.stopping()
            if sd.sd.failures:
                self.counters["sd_notify.failed"] = sd.sd.failures
            self._detach()
            if self.ground is not None:
                self.ground.close()
            # Undeclare and close before the loop goes: an open callback subscriber otherwise hangs exit.
            if fleet is not None:
                fleet.close()
            if zsub is not None:
                with contextlib.suppress(Exception):
                    zsub.undeclare()
            if zsession is not None:
                with contextlib.suppress(Exception):
                    zsession.close()
            self._loop = None
            log.info("stopping: %s", self.summary())

    def _open_fleet(self, session):
        """The fleet publisher (companion/ground/fleet.py) on the service's Zenoh session, or None."""
        if session is None or not self.cfg.fleet.enabled:
            return None
        from companion.ground.fleet import FleetPublisher

        try:
            return FleetPublisher(session, self)
        except Exception as e:  # zenoh.ZError: the service goes on without the fleet
            log.error("fleet publisher: %s; continuing without it", e)
            return None

    def _open_zenoh(self):
        from companion.adapters.zenoh_io import ZenohConfig, open_session, tracks_key

        z = self.cfg.zenoh
        try:
            zc = ZenohConfig(  # shared memory off by default: [zenoh] shared_memory in config/companion.toml
                z.mode, list(z.listen), list(z.connect), z.multicast_scouting, shared_memory=z.shared_memory
            )
            session = open_session(zc)
        except ValueError as e:
            log.error("%s; continuing without camera tracks", e)
            self.counters["zenoh.open_failed"] += 1
            return None, None
        key = tracks_key(self.cfg.vehicle)
        sub = session.declare_subscriber(key, lambda sample: self.on_tracks_payload(sample.payload.to_bytes()))
        log.info(
            "zenoh: %s, listening %s, connecting %s, shared memory %s; tracks on %s",
            z.mode,
            z.listen,
            z.connect,
            "on" if z.shared_memory else "off",
            key,
        )
        return session, sub


def open_autopilot_link(cfg: ServiceConfig):
    """The configured autopilot link (first open and every reopen); raises ValueError with one clear line."""
    return open_link(
        cfg.link.url,
        source_system=1,
        source_component=cfg.outputs.component_id,
        baud=cfg.link.baud,
        rcvbuf_bytes=cfg.link.udp_rcvbuf_bytes,
    )


def run_service(cfg: ServiceConfig, health_file: str | None = None, early_stop: threading.Event | None = None) -> int:
    """Open the link and run until SIGINT/SIGTERM. Returns the exit status. ``health_file`` receives the
    final :meth:`CompanionService.health` as JSON; ``early_stop`` is a stop requested before the event loop's
    own signal handlers exist."""
    early_stop = early_stop or threading.Event()
    if early_stop.is_set():
        return 0
    from companion.onboard.gcs import make_ground_station

    try:
        ground = make_ground_station(cfg)  # persisted parameters onto cfg first: what runs is what is logged
    except ValueError as e:
        print(f"companion: error: {e}", file=sys.stderr, flush=True)
        return 2
    conn = None
    try:
        conn = open_autopilot_link(cfg)
    except ValueError as e:
        if not cfg.link.url.startswith(("tcp:", "/dev/")):
            print(f"companion: error: {e}", file=sys.stderr, flush=True)
            return 2
        # A TCP server or serial device that is not there yet: a daemon waits for it.
        log.warning("%s; retrying every second", e)
    rec = None
    if cfg.recording.enabled:
        from companion.record.recording import Recorder, RecorderLogHandler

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
        await svc.run(stop)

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
