"""The ground station's share of the radio: what goes to it (forwarded autopilot frames and our own messages,
signed when signing is on, within a byte budget) and what goes from it to the autopilot. The routing rules are in
``companion.onboard.gcs``'s docstring; this module carries frames, it decides nothing about them."""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, MutableMapping

from companion.adapters.gcs_endpoint import Endpoint
from companion.adapters.mavlink_dialect import mavlink
from companion.adapters.signing import LinkSigning
from companion.onboard.health import Gcs

log = logging.getLogger("companion.onboard.gcs")

M = mavlink
# What the ground station is given first within the byte budget, whoever sent it.
PRIORITY = frozenset({M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_STATUSTEXT, M.MAVLINK_MSG_ID_PARAM_VALUE,
                      M.MAVLINK_MSG_ID_COMMAND_ACK})  # fmt: skip
FORWARD_SHARE = 0.75  # of gcs.max_bytes_per_s, at most, for forwarded frames outside PRIORITY
# Ours for the autopilot only: its replies are not forwarded either.
AUTOPILOT_ONLY = frozenset({M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT})
# Our messages that carry their sample's sensor time (field, seconds per unit): their ground-station rate counts
# on it, as the outputs do (a batch of samples read at once is not one instant); the others count on host time.
_SENSOR_TIME = {
    M.MAVLINK_MSG_ID_ATTITUDE: ("time_boot_ms", 1e-3),
    M.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE: ("usec", 1e-6),
    M.MAVLINK_MSG_ID_VISION_SPEED_ESTIMATE: ("usec", 1e-6),
    M.MAVLINK_MSG_ID_ODOMETRY: ("time_usec", 1e-6),
}
_BUDGET_DROPPED = {"priority": Gcs.TX_BUDGET_DROPPED_PRIORITY, "forwarded": Gcs.TX_BUDGET_DROPPED_FORWARDED,
                   "own": Gcs.TX_BUDGET_DROPPED_OWN}  # fmt: skip


class ByteBudget:
    """At most ``rate`` bytes in any window of ``WINDOW_S`` (by the ``now`` given), of which frames marked
    ``limited`` at most ``limited_share``. ``rate`` 0: no limit."""

    WINDOW_S = 1.0

    def __init__(self, rate: float, limited_share: float) -> None:
        self.rate, self.limited_cap = rate, rate * limited_share
        self._sent: deque[tuple[float, int, bool]] = deque()  # (time, bytes, limited) within the window
        self.total = self.limited = 0

    def admit(self, n: int, limited: bool, now: float) -> bool:
        """True (and counted in the window) when ``n`` more bytes fit now."""
        if self.rate <= 0:
            return True
        sent = self._sent
        while sent and now - sent[0][0] >= self.WINDOW_S:
            _, k, lim = sent.popleft()
            self.total -= k
            if lim:
                self.limited -= k
        if self.total + n > self.rate or (limited and self.limited + n > self.limited_cap):
            return False
        sent.append((now, n, limited))
        self.total += n
        if limited:
            self.limited += n
        return True


class GcsForwarder:
    """Frames to the ground-station ``endpoint`` and to the autopilot. ``counters``: the service's; ``clock``: the
    host time of the byte budget and of our host-timed ground-station rates."""

    def __init__(self, gcs_cfg, component_id: int, endpoint: Endpoint | None, gcs_signing: LinkSigning | None,
                 counters: MutableMapping[str, int] | None, clock: Callable[[], float]) -> None:  # fmt: skip
        self.endpoint = endpoint
        self.gcs_signing = gcs_signing
        self.counters = counters
        self.ap_signing: LinkSigning | None = None  # the autopilot link's, once attached
        self.mav = M.MAVLink(None, srcSystem=1, srcComponent=component_id)  # our frames to the GCS
        self.clock = clock
        self.budget = ByteBudget(gcs_cfg.max_bytes_per_s, FORWARD_SHARE)
        self._own_hz = {
            M.MAVLINK_MSG_ID_ATTITUDE: gcs_cfg.attitude_hz,
            M.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE: gcs_cfg.estimate_hz,
            M.MAVLINK_MSG_ID_VISION_SPEED_ESTIMATE: gcs_cfg.estimate_hz,
            M.MAVLINK_MSG_ID_ODOMETRY: gcs_cfg.estimate_hz,
            M.MAVLINK_MSG_ID_HEARTBEAT: gcs_cfg.heartbeat_hz,
        }
        self._own_next: dict[int, tuple[float, float]] = {}  # message id → (next time due, last time sent)

    def own(self, msg, system_id: int) -> None:
        """Send one of our messages (as ``system_id``) to the ground station, at its ground-station rate
        (``[gcs]``), packed here with this link's own sequence: a message sent at 50 Hz to the autopilot and 5 Hz
        here is then not 90 % loss to the ground station."""
        if self.endpoint is None:
            return
        c, mid = self.counters, msg.get_msgId()
        if mid in AUTOPILOT_ONLY:
            c[Gcs.OWN_AUTOPILOT_ONLY] += 1  # our requests to the autopilot are not the ground station's business
            return
        hz = self._own_hz.get(mid)
        if hz is not None:
            field, unit = _SENSOR_TIME.get(mid, (None, 0.0))
            t = getattr(msg, field) * unit if field is not None else self.clock()
            nxt, last = self._own_next.get(mid, (-math.inf, -math.inf))
            if t < last:
                nxt = -math.inf  # the clock went back (an autopilot reboot, a filter reset): start again
            if hz <= 0 or t < nxt - 0.1 / hz:  # a little early is on time: a 1 Hz timer's jitter halves no rate
                c[Gcs.OWN_DECIMATED] += 1
                return
            base = nxt if nxt > -math.inf else t
            self._own_next[mid] = (max(base + 1.0 / hz, t - 0.5 / hz), t)  # on time on average, not drifting late
        mav = self.mav
        mav.srcSystem = system_id
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self.to_gcs(frame, mid, forwarded=False)

    def to_gcs(self, frame, mid: int, forwarded: bool) -> None:
        """One frame to the ground station: signed when signing is on, dropped and counted when over budget."""
        if self.gcs_signing is not None:
            signed = self.gcs_signing.sign(frame)
            if signed is None:
                self.counters[Gcs.TX_UNSIGNABLE] += 1  # MAVLink 1 or an unknown message: not on a signed link
                return
            frame = signed
        priority = mid in PRIORITY
        if not self.budget.admit(len(frame), forwarded and not priority, self.clock()):
            self.counters[_BUDGET_DROPPED["priority" if priority else "forwarded" if forwarded else "own"]] += 1
            return
        self.endpoint.send(frame)

    def to_autopilot(self, frame, conn, link_up: bool) -> None:
        """One frame from the ground station to the autopilot over ``conn`` (signed when that link signs)."""
        c = self.counters
        if not link_up or conn is None:
            c[Gcs.RELAY_LINK_DOWN] += 1
            return
        if self.ap_signing is not None:
            frame = self.ap_signing.sign(frame)
            if frame is None:
                c[Gcs.RELAY_UNSIGNABLE] += 1
                return
        try:
            conn.write(bytes(frame))
            c[Gcs.RELAYED] += 1
        except OSError as e:
            c[Gcs.RELAY_ERROR] += 1
            log.debug("relay to the autopilot failed: %s", e)
