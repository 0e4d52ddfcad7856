"""The service's one output gate, on sensor time: ATTITUDE at ``outputs.attitude_hz`` once the filter has an
attitude; the estimate (VISION_POSITION_ESTIMATE, VISION_SPEED_ESTIMATE, ODOMETRY) at
``outputs.vision_position_hz`` once it has one, an origin and a heading known well enough. Encoding is
``adapters.mavlink_out``'s; sending is the service's."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

from companion.adapters.mavlink_out import MavlinkOut
from companion.nav.navigator import Navigator
from companion.onboard.health import HostRate, Svc
from companion.onboard.host_clock import HostClock
from companion.onboard.reset_counter import ResetCounterStore

# ArduPilot's EKF3 drops an external-nav sample that comes less than this after the one it took (extNavIntervalMin).
EXTNAV_MIN_INTERVAL_S = 0.020


def next_vpe_time(scheduled: float, sent: float, hz: float) -> float:
    """When the VISION_POSITION_ESTIMATE after the one sent at sensor time ``sent`` is due: on the ``hz`` grid,
    never less than EXTNAV_MIN_INTERVAL_S after ``sent``. Outputs go out on IMU epochs, so after a hole in the IMU
    stream the late one is followed by the next on the grid; without the floor that one came 10 ms later and
    EKF3 dropped it."""
    return max(scheduled + 1.0 / hz, sent + EXTNAV_MIN_INTERVAL_S)


def heading_usable(est, max_heading_sd_deg: float) -> bool:
    """The heading is known (not tilt only) and its σ below ``max_heading_sd_deg``: the gate of
    VISION_POSITION_ESTIMATE, VISION_SPEED_ESTIMATE and ODOMETRY (an EKF using our yaw never gets a wrong one)."""
    return est.heading_known and float(est.sd_euler_rad[2]) < math.radians(max_heading_sd_deg)


class OutputHooks(Protocol):
    """What the gate reads of the service at each output epoch (``CompanionService`` implements it)."""

    nav: Navigator
    out: MavlinkOut
    counters: Any
    rec: Any  # companion.onboard.recording.Recorder, or None
    clock: HostClock
    rates: dict[str, HostRate]
    reset_counter: ResetCounterStore
    origin: tuple[float, float, float] | None  # lat_rad, lon_rad, alt_m
    origin_jumps: int  # origins adopted after the first: positions jumped with each
    on_estimate: Callable[[float, Any], None] | None  # at every estimate epoch (replay)
    mavlink_out: bool  # False: nobody reads the MAVLink outputs (a replay without --out)
    host_clock: bool  # live: host-time bookkeeping (rates, latency)

    def send(self, msg: Any) -> None: ...


class OutputGate:
    """:meth:`emit` at every IMU epoch that advanced the filter; :meth:`reset` after a filter reset."""

    def __init__(self, outputs_cfg, svc: OutputHooks, monotonic: Callable[[], float]) -> None:
        self.cfg = outputs_cfg
        self.svc = svc
        self._monotonic = monotonic
        self._next_att = -math.inf
        self._next_vpe = -math.inf

    def reset(self) -> None:
        """Due at once: the filter restarted, its sensor time with it."""
        self._next_att = self._next_vpe = -math.inf

    def emit(self, t: float) -> None:
        svc = self.svc
        if not svc.mavlink_out:
            # Nobody reads the MAVLink outputs (a replay without --out): only the estimate at their epochs.
            if t >= self._next_vpe and svc.on_estimate is not None and (est := svc.nav.estimate()) is not None:
                self._next_vpe = next_vpe_time(self._next_vpe, t, self.cfg.vision_position_hz)
                svc.on_estimate(t, est)
            return
        out = self.cfg
        if t < self._next_att and t < self._next_vpe:
            return
        host = self._monotonic() if svc.host_clock else None
        if t >= self._next_att:
            att = svc.nav.attitude()
            if att is None:
                return
            self._next_att = max(self._next_att + 1.0 / out.attitude_hz, t - 0.5 / out.attitude_hz)
            svc.send(svc.out.attitude(t, att))
            if host is not None:
                svc.rates["ATTITUDE"].add(host)
                svc.clock.output(t)
        if t < self._next_vpe:
            return
        est = svc.nav.estimate()
        if est is None:
            return
        self._next_vpe = next_vpe_time(self._next_vpe, t, out.vision_position_hz)
        if svc.on_estimate is not None:
            svc.on_estimate(t, est)
        if not heading_usable(est, out.max_heading_sd_deg):
            svc.counters[Svc.TX_HELD_HEADING] += 1  # no position or pose with a heading that is not known well
            return
        if svc.origin is not None:
            rc = (svc.reset_counter.base + est.reset_counter + svc.origin_jumps) & 0xFF
            svc.reset_counter.sent(rc)
            ned, msgs = svc.out.estimate(t, est, svc.origin, rc, out.odometry)
            for m in msgs:
                svc.send(m)
            if host is not None:
                svc.rates["VISION_POSITION_ESTIMATE"].add(host)
            if svc.rec is not None:
                svc.rec.estimate(t, est, ned)
