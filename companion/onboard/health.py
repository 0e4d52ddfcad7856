"""The health model of ``companion run``, defined once: counter names, the facts derived from them, severities and
rate meters. The health file, the 5 s health line, systemd's STATUS=, the fleet summary, the GCS, the fault watch
and ``bench/soak.py`` all read these, so that a word such as "dropped" or "vision active" means one thing.

Two counter namespaces exist and are kept apart by type: the service's (``health()["service"]``: :class:`Svc`,
what arrived, what it sent, what the adapters refused before the navigator saw it; the families :func:`rx` and
:func:`tx`; :class:`Gcs`, the ground station's) and the navigator's own (``health()["navigator"]``: :class:`Nav`,
companion/nav). All are ``StrEnum``: a member is its string, so the health JSON and recorded snapshots keep their
keys.

``imu.malformed`` and ``gps.no_3d_fix`` stand in both namespaces, as ``Svc`` and ``Nav`` members, on purpose: the
same refusal made at two layers. The adapters (``adapters/samples.py``, the GPS ingests) refuse a reading with a
non-finite value and a fix without a 3D fix, counted by the service (``<source>.<reason>``,
``CompanionService.take``); the navigator refuses them again for callers that give it samples directly (the
simulator's in-process flights, the benches), and also an IMU interval that is not positive, counted as its own.
A sample refused by the adapter never reaches the navigator, so the two never count the same sample; the readers
that add them up (:func:`gps_rejected`) read each from its own namespace. The names stay alike because the
navigator's counters and the simulator's campaign checks (``svc.gps.no_3d_fix``) are read by name elsewhere.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, StrEnum


class Severity(IntEnum):
    """MAV_SEVERITY, with the log level it is logged at: one severity for the log and the ground station."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7

    @property
    def log_level(self) -> int:
        if self <= Severity.CRITICAL:
            return logging.CRITICAL
        if self == Severity.ERROR:
            return logging.ERROR
        if self == Severity.WARNING:
            return logging.WARNING
        return logging.DEBUG if self == Severity.DEBUG else logging.INFO


class Svc(StrEnum):
    """The service's counters (``health()["service"]``). Families formatted at run time: ``rx.<MSG>``,
    ``tx.<MSG>``, ``imu.<ingest reason>``, ``gps.<fix reason>``, ``tracks.<decode reason>``, ``fleet.<kind>``."""

    MAVLINK_BAD_DATA = "mavlink.bad_data"
    MAVLINK_BAD_CRC = "mavlink.bad_crc"
    MAVLINK_PARSE_ERROR = "mavlink.parse_error"
    RX_UNKNOWN = "rx.unknown"
    RX_OTHER_AUTOPILOT = "rx.other_autopilot"
    RX_OTHER_SYSTEM = "rx.other_system"
    LINK_HEARTBEAT_OTHER_ADDRESS = "link.heartbeat_other_address"
    LINK_LOST = "link.lost"
    LINK_REOPENED = "link.reopened"
    LINK_REOPEN_FAILED = "link.reopen_failed"
    TX_LINK_DOWN = "tx.link_down"
    TX_ERROR = "tx.error"
    TX_HELD_HEADING = "tx.held_heading"  # an estimate not sent: its heading not known well enough
    # While the navigation core loads (onboard/early.py): frames held for it, dropped past the bound, not held
    # from a signed link (parsed before its key was installed), HEARTBEATs sent meanwhile.
    STARTUP_HELD = "startup.held"
    STARTUP_DROPPED = "startup.dropped"
    STARTUP_UNVERIFIED = "startup.unverified"
    STARTUP_TX_HEARTBEAT = "startup.tx_heartbeat"
    STARTUP_TX_STREAM_REQUEST = "startup.tx_stream_request"
    TIMESYNC_NO_CLOCK = "timesync.no_clock"
    ORIGIN_INVALID = "origin.invalid"
    IMU_ABSURD = "imu.absurd"  # an ingest reason: the adapter refused the sample's values
    IMU_MALFORMED = "imu.malformed"  # replay: a log record the adapter could not read (the navigator has its own)
    IMU_MESSAGE_CHANGES = "imu.message_changes"
    IMU_CONFIGURED_ABSENT = "imu.configured_absent"
    IMU_STALLED = "imu.stalled"
    IMU_RATE_LOW = "imu.rate_low"
    GPS_NO_3D_FIX = "gps.no_3d_fix"  # refused by the adapter, never given to the navigator
    GPS_MALFORMED = "gps.malformed"
    TRACKS_RECEIVED = "tracks.received"
    TRACKS_SUPERSEDED = "tracks.superseded"
    TRACKS_TIME_FAR = "tracks.time_far"
    TRACKS_GAP = "tracks.gap"
    TRACKS_SILENT = "tracks.silent"
    VISION_BLIND = "vision.blind"
    ZENOH_OPEN_FAILED = "zenoh.open_failed"
    SD_NOTIFY_FAILED = "sd_notify.failed"
    RESET_COUNTER_FILE_BAD = "reset_counter_file.bad"
    RESET_COUNTER_FILE_WRITE_FAILED = "reset_counter_file.write_failed"
    FLEET_ERROR = "fleet.error"
    FLEET_PUT_ERROR = "fleet.put_error"


RX, TX = "rx.", "tx."  # the families of messages received and sent, by type: rx.RAW_IMU, tx.ATTITUDE


def rx(mtype: str) -> str:
    """The service's counter of messages of type ``mtype`` received from the autopilot (:data:`RX` family)."""
    return RX + mtype


def tx(mtype: str) -> str:
    """The service's counter of messages of type ``mtype`` sent to the autopilot (:data:`TX` family)."""
    return TX + mtype


class Gcs(StrEnum):
    """The ground station's counters (``health()["service"]``, beside :class:`Svc`): its link (``gcs.*``; the
    endpoint's own byte and peer counters are ``gcs.`` + ``adapters.gcs_endpoint.EndpointCounter``), the
    parameter protocol (``params.*``), commands (``command.*``) and MAVLink FTP (``ftp.*``)."""

    RX = "gcs.rx"
    RX_BAD_DATA = "gcs.rx_bad_data"
    RX_FOR_US = "gcs.rx_for_us"
    RX_SIGNED = "gcs.rx_signed"
    RX_UNSIGNED_ALLOWED = "gcs.rx_unsigned_allowed"
    RX_REJECTED_UNSIGNED = "gcs.rx_rejected_unsigned"
    RX_REJECTED_BAD_SIGNATURE = "gcs.rx_rejected_bad_signature"
    RX_REJECTED_REPLAYED = "gcs.rx_rejected_replayed"
    FWD_FOR_US = "gcs.fwd_for_us"
    OWN_AUTOPILOT_ONLY = "gcs.own_autopilot_only"
    OWN_DECIMATED = "gcs.own_decimated"
    TX_UNSIGNABLE = "gcs.tx_unsignable"
    TX_BUDGET_DROPPED_PRIORITY = "gcs.tx_budget_dropped_priority"
    TX_BUDGET_DROPPED_FORWARDED = "gcs.tx_budget_dropped_forwarded"
    TX_BUDGET_DROPPED_OWN = "gcs.tx_budget_dropped_own"
    RELAYED = "gcs.relayed"
    RELAY_LINK_DOWN = "gcs.relay_link_down"
    RELAY_UNSIGNABLE = "gcs.relay_unsignable"
    RELAY_ERROR = "gcs.relay_error"
    SETUP_SIGNING_IGNORED = "gcs.setup_signing_ignored"
    PARAMS_LIST = "params.list"
    PARAMS_READ = "params.read"
    PARAMS_SET = "params.set"
    PARAMS_UNKNOWN = "params.unknown"
    PARAMS_REJECTED = "params.rejected"
    PARAMS_SAVE_FAILED = "params.save_failed"
    PARAMS_REFUSED_UNSIGNED = "params.refused_unsigned"
    PARAMS_REFUSED_SOURCE = "params.refused_source"
    COMMAND_RESET = "command.reset"
    COMMAND_UNSUPPORTED = "command.unsupported"
    COMMAND_REFUSED_UNSIGNED = "command.refused_unsigned"
    COMMAND_REFUSED_SOURCE = "command.refused_source"
    FTP_REFUSED = "ftp.refused"


GCS_ENDPOINT_PREFIX = "gcs."  # the ground-station endpoint's counters: this + adapters.gcs_endpoint.EndpointCounter


class Nav(StrEnum):
    """The navigator's counters that the service's health reads (``health()["navigator"]``)."""

    IMU_RECEIVED = "imu.received"
    IMU_DUPLICATE = "imu.duplicate"
    IMU_OUT_OF_ORDER = "imu.out_of_order"
    IMU_MALFORMED = "imu.malformed"
    IMU_TIME_BACKWARD = "imu.time_backward"
    IMU_TIME_OUTLIER = "imu.time_outlier"
    IMU_SPIKE = "imu.spike"
    IMU_GAP = "imu.gap"
    GPS_DUPLICATE = "gps.duplicate"
    GPS_NO_3D_FIX = "gps.no_3d_fix"  # a fix the navigator was given and would not use
    GPS_RECEIVED = "gps.received"
    GPS_POS_FUSED = "gps_pos.fused"
    GPS_POS_GATED = "gps_pos.gated"
    GPS_VEL_GATED = "gps_vel.gated"
    VISION_FUSED = "vision.fused"
    IMU_TIME_FORWARD = "imu.time_forward"
    GPS_MALFORMED = "gps.malformed"
    GPS_STALE = "gps.stale"
    GPS_LOST = "gps.lost"
    PENDING_OVERFLOW = "pending.overflow"
    FILTER_RESET = "filter.reset"
    FILTER_DIVERGED = "filter.diverged"
    FRAME_MALFORMED = "frame.malformed"


# Navigator IMU counters that are samples it refused (the rest of imu.* are statistics of accepted ones).
IMU_REJECTED = (
    Nav.IMU_DUPLICATE, Nav.IMU_OUT_OF_ORDER, Nav.IMU_MALFORMED, Nav.IMU_TIME_BACKWARD, Nav.IMU_TIME_OUTLIER,
    Nav.IMU_SPIKE,
)  # fmt: skip


# -- derived facts ---------------------------------------------------------------------------------------------
def imu_dropped(svc: Mapping[str, int], nav: Mapping[str, int]) -> int:
    """IMU samples dropped anywhere: every navigator ``imu.*`` counter but ``imu.received``, and the adapter's
    absurd values."""
    return sum(v for k, v in nav.items() if k.startswith("imu.") and k != Nav.IMU_RECEIVED) + svc.get(Svc.IMU_ABSURD, 0)


def gps_rejected(svc: Mapping[str, int], nav: Mapping[str, int]) -> int:
    """GPS fixes not fused: gated by the filter, or without a 3D fix (refused by the adapter or the navigator)."""
    return nav.get(Nav.GPS_POS_GATED, 0) + nav.get(Nav.GPS_NO_3D_FIX, 0) + svc.get(Svc.GPS_NO_3D_FIX, 0)


def mavlink_bad(svc: Mapping[str, int]) -> int:
    """Bytes or frames from the autopilot link that were not a message."""
    return svc.get(Svc.MAVLINK_BAD_DATA, 0) + svc.get(Svc.MAVLINK_BAD_CRC, 0) + svc.get(Svc.MAVLINK_PARSE_ERROR, 0)


ACTIVE_SD_YAW_RAD = math.radians(5.0)  # HEARTBEAT ACTIVE (not STANDBY) once heading σ is below this


def nav_active(healthy: bool, sd_yaw_rad: float | None) -> bool:
    """The STANDBY/ACTIVE decision of our HEARTBEAT: a healthy filter with heading σ below 5°."""
    return healthy and sd_yaw_rad is not None and sd_yaw_rad < ACTIVE_SD_YAW_RAD


class VisionActivity:
    """ "Vision active": a vision update fused within ``window_s`` of sensor time (``diagnostics.vision_lost_s``).

    :meth:`update` from the navigator's ``vision.fused`` count and its sensor time; every reader (GCS, fleet,
    systemd, health) asks :meth:`active`."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.fused = 0
        self.last_fused_t: float | None = None

    def update(self, fused: int, t: float | None) -> None:
        if fused != self.fused:
            self.fused = fused
            self.last_fused_t = t

    def reset(self) -> None:
        """Vision turned off: not active until the next fused update."""
        self.last_fused_t = None

    def active(self, t: float | None) -> bool:
        last = self.last_fused_t
        return last is not None and t is not None and t - last <= self.window_s

    def silent_s(self, t: float) -> float | None:
        """Sensor seconds since the last fused update (None: never fused)."""
        return None if self.last_fused_t is None else t - self.last_fused_t


# -- rates -----------------------------------------------------------------------------------------------------
class RateMeter:
    """Messages per second of sensor time over the last ``window`` messages (what the IMU delivers, whatever the
    speed-up: the slow-IMU warning)."""

    def __init__(self, window: int = 200) -> None:
        self._t: deque[float] = deque(maxlen=window)
        self.add = self._t.append  # called per sample: the deque's own method, without a Python frame

    def rate(self) -> float:
        if len(self._t) < 2 or self._t[-1] <= self._t[0]:
            return 0.0
        return (len(self._t) - 1) / (self._t[-1] - self._t[0])


class HostRate:
    """Events per second of host time over the last ``window_s``, which falls to 0 when the stream stops, and
    the age of the last event. ``add(now)`` per event (a deque append)."""

    def __init__(self, window_s: float = 5.0, cap: int = 20_000) -> None:
        self.window_s = window_s
        self._t: deque[float] = deque(maxlen=cap)
        self.add = self._t.append
        self._first: float | None = None
        self._last: float | None = None

    def rate(self, now: float) -> float:
        t = self._t
        if not t:
            return 0.0
        if self._first is None:
            self._first = t[0]
        self._last = t[-1]  # what age_s reads once the window has emptied
        start = now - self.window_s
        while t and t[0] < start:
            t.popleft()
        if not t:
            return 0.0
        # Until a whole window has passed since the first event, the span so far (not an underestimate at start)
        span = min(self.window_s, now - self._first)
        if len(t) == t.maxlen:
            span = min(span, now - t[0])
        return len(t) / span if span > 0 else 0.0

    def age_s(self, now: float) -> float | None:
        """Host seconds since the last event (None: none yet)."""
        last = self._t[-1] if self._t else self._last
        return None if last is None else now - last


def age_text(age_s: float | None) -> str:
    return "never" if age_s is None else f"{age_s:.1f} s ago"


@dataclass(frozen=True)
class Snapshot:
    """What the fleet publisher and the ground station read of the service's health, at one host time."""

    link_up: bool
    autopilot_heard: bool
    system_id: int
    healthy: bool
    active: bool
    vision_enabled: bool
    vision_active: bool
    imu_rate_hz: float
    attitude_hz: float
    vision_position_hz: float
    imu_age_s: float | None
    imu_received: int
    imu_dropped: int
    gps_fused: int
    gps_rejected: int
    tracks_received: int
    vision_fused: int
    mavlink_bad: int
    resets: int
    link_lost: int
    latency_median_ms: float
    time_s: float | None  # the filter's sensor time
