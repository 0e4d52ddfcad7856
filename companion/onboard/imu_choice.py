"""Which IMU message the service navigates with (``imu.message``): the configured one; with "auto", the autopilot's
flavour (PX4's HEARTBEAT: HIGHRES_IMU, any other: RAW_IMU) and, when another IMU message arrives for a while and
ours never has, that one. A configured message that never arrives while another does is warned about once.

Decisions are on the messages' own sensor time, so a replay decides as the flight did."""

from __future__ import annotations

import logging
from collections.abc import Callable, MutableMapping

from companion.adapters.mavlink_dialect import mavlink
from companion.adapters.mavlink_ingest import IMU_AUTO, ImuIngest, imu_time_s
from companion.onboard.health import Svc

log = logging.getLogger("companion")

IMU_BY_AUTOPILOT = {mavlink.MAV_AUTOPILOT_PX4: "HIGHRES_IMU"}  # imu.message "auto"; any other autopilot: RAW_IMU


def imu_for_autopilot(imu_cfg, autopilot: int) -> str:
    """The IMU message to navigate with, and to ask for, once an autopilot's HEARTBEAT says its ``autopilot``
    type: the configured message, or with "auto" the autopilot's flavour."""
    return IMU_BY_AUTOPILOT.get(autopilot, "RAW_IMU") if imu_cfg.message == IMU_AUTO else imu_cfg.message
# Another IMU message arriving for this long (its own sensor time) while ours never has: imu.message "auto" takes
# it, a configured one is warned about.
OTHER_IMU_AFTER_S = 3.0
OTHER_IMU_MIN_MESSAGES = 10  # ... and at least this many of it


class ImuChoice:
    """``ingest``: the adapter of the message chosen; ``chosen_by``: "config", "default" (auto, nothing heard
    yet), "heartbeat" or "arrival"; ``instead``: the message warned about, arriving instead of the configured."""

    def __init__(self, imu_cfg, counters: MutableMapping[str, int], say: Callable[..., None]) -> None:
        self.cfg = imu_cfg
        self.counters = counters
        self.say = say
        self.auto = imu_cfg.message == IMU_AUTO
        # Until the autopilot's HEARTBEAT says otherwise, auto means ArduPilot's RAW_IMU.
        self.ingest = ImuIngest("RAW_IMU" if self.auto else imu_cfg.message, imu_cfg.instance, imu_cfg.rate_hz)
        self.chosen_by = "default" if self.auto else "config"
        # Until our IMU message first arrives: other IMU message → (its first sensor time, messages). A message
        # that arrived and then stops is a stall, said by STATUS= and health, not a wrong choice.
        self.seen = False
        self._other: dict[str, tuple[float, int]] = {}
        self.instead: str | None = None

    def ours_arrived(self) -> None:
        """The first message of the chosen type arrived (``seen``): that settles the choice."""
        self.seen = True
        self._other.clear()
        self.instead = None

    def on_heartbeat(self, autopilot: int, first: bool) -> bool:
        """The followed autopilot's HEARTBEAT (``first``: the first from it); True when the choice changed."""
        if self.auto and (first or self.chosen_by == "default"):
            return self._choose(imu_for_autopilot(self.cfg, autopilot), "heartbeat")
        return False

    def on_other(self, msg, mtype: str) -> bool:
        """An IMU message that is not ours: after OTHER_IMU_AFTER_S of it without ours ever, take it (auto; True
        when that is a change, the streams to ask for change with it) or warn."""
        if self.seen:
            return False
        t = imu_time_s(msg)
        first, n = self._other.get(mtype, (t, 0))
        if t < first:  # its clock went back (a reboot): count from here
            first, n = t, 0
        self._other[mtype] = (first, n + 1)
        # A stream, not one message with a corrupt time far ahead
        if t - first < OTHER_IMU_AFTER_S or n < OTHER_IMU_MIN_MESSAGES:
            return False
        if self.auto:
            return self._choose(mtype, "arrival")
        if self.instead is None:
            ours = self.ingest.message
            self.instead = mtype
            self.counters[Svc.IMU_CONFIGURED_ABSENT] += 1
            log.warning(
                "imu.message %s does not arrive while %s does (%.0f s): nothing to navigate with; set imu.message "
                '= "%s" or "auto"',
                ours,
                mtype,
                t - first,
                mtype,
            )
            self.say(f"no {ours}, {mtype} arrives", mavlink.MAV_SEVERITY_WARNING, logged=True)
        return False

    def _choose(self, message: str, why: str) -> bool:
        """imu.message "auto": take ``message`` from now on; True if that is a change."""
        self.chosen_by = why
        old = self.ingest.message
        if message == old:
            return False
        self.ingest = ImuIngest(message, self.cfg.instance, self.cfg.rate_hz)
        self.seen = False
        self._other.clear()
        self.counters[Svc.IMU_MESSAGE_CHANGES] += 1
        log.info("IMU message %s (from the %s), was %s", message, why, old)
        self.say(f"IMU {message} ({why})", mavlink.MAV_SEVERITY_NOTICE, logged=True)
        return True
