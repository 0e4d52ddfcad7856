"""The ground-station side of an ArduPilot SITL: a MAVLink 2 link to its SERIAL0 (:class:`GroundStation`:
parameters, missions, modes, arming) and everything heard there (:class:`Recorder`), stamped with autopilot boot time.

Truth: SIMSTATE has no timestamp. It is asked for at the same interval as ATTITUDE, so both leave in the same
stream bucket of one scheduler tick, and each SIMSTATE is stamped with the ``time_boot_ms`` of the autopilot's
ATTITUDE sent just before it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

COMPANION_COMPONENT = 197
ATTITUDE, SIMSTATE, SIM_STATE, SYSTEM_TIME, GLOBAL_POSITION_INT = 30, 164, 108, 2, 33
EKF_STATUS_REPORT, MISSION_CURRENT, HEARTBEAT, GPS_RAW_INT = 193, 42, 0, 24


def connect(port: int, source_system: int = 255, timeout_s: float = 20.0) -> Any:
    """A pymavlink MAVLink 2 connection to a SITL serial port (retried while the SITL opens it)."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            return mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=source_system, autoreconnect=True)
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


# ---- the ground-station side ------------------------------------------------------------------------------------


@dataclass
class Recorder:
    """Everything the ground-station link hears, stamped with autopilot boot time [s]."""

    truth: list[tuple[float, float, float, float, float, float, float]] = field(default_factory=list)  # t r p y lat lon
    autopilot_att: list[tuple[float, float, float, float]] = field(default_factory=list)
    companion_att: list[tuple[float, float, float, float]] = field(default_factory=list)
    statustext: list[tuple[float, str]] = field(default_factory=list)
    companion_heartbeat: list[tuple[float, int, int]] = field(default_factory=list)  # (t, system_status, heading)
    ekf_flags: list[tuple[float, int]] = field(default_factory=list)
    mission_seq: list[tuple[float, int]] = field(default_factory=list)
    modes: list[tuple[float, int, bool]] = field(default_factory=list)  # (t, custom_mode, armed)
    relative_alt_m: list[tuple[float, float]] = field(default_factory=list)
    gps: list[tuple[float, float, float, float]] = field(default_factory=list)  # (stamp [s], lat, lon [deg], speed)
    vpe: list[tuple[float, float, int]] = field(default_factory=list)  # companion VPE (boot t, usec [s], reset)
    timesync: dict[str, int] = field(default_factory=dict)  # TIMESYNC seen per "sys:comp tc1=0|tc1>0"
    t_boot_s: float = 0.0  # the newest autopilot time heard
    mission_cmds: list[int] = field(default_factory=list)  # the uploaded mission's commands, by sequence number
    restart_s: float | None = None  # when the companion was killed and started again
    _last_att_ms: int | None = None

    def on_message(self, m: Any) -> None:
        t = m.get_type()
        comp = m.get_srcComponent()
        if t == "ATTITUDE":
            row = (m.time_boot_ms * 1e-3, m.roll, m.pitch, m.yaw)
            if comp == COMPANION_COMPONENT:
                self.companion_att.append(row)
            elif comp == 1:
                self._last_att_ms = m.time_boot_ms
                self.t_boot_s = max(self.t_boot_s, row[0])
                self.autopilot_att.append(row)
        elif t == "SIMSTATE" and self._last_att_ms is not None:
            self.truth.append((self._last_att_ms * 1e-3, m.roll, m.pitch, m.yaw, m.lat * 1e-7, m.lng * 1e-7, math.nan))
        elif t == "SYSTEM_TIME" and comp == 1:
            self.t_boot_s = max(self.t_boot_s, m.time_boot_ms * 1e-3)
        elif t == "STATUSTEXT":
            self.statustext.append((self.t_boot_s, f"{m.get_srcComponent()}: {m.text}"))
        elif t == "HEARTBEAT":
            if comp == COMPANION_COMPONENT:
                self.companion_heartbeat.append((self.t_boot_s, m.system_status, m.custom_mode))
            elif comp == 1:
                armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if not self.modes or self.modes[-1][1:] != (m.custom_mode, armed):
                    self.modes.append((self.t_boot_s, m.custom_mode, armed))
        elif t == "EKF_STATUS_REPORT":
            if not self.ekf_flags or self.ekf_flags[-1][1] != m.flags:
                self.ekf_flags.append((self.t_boot_s, m.flags))
        elif t == "MISSION_CURRENT":
            if not self.mission_seq or self.mission_seq[-1][1] != m.seq:
                self.mission_seq.append((self.t_boot_s, m.seq))
        elif t == "VISION_POSITION_ESTIMATE" and comp == COMPANION_COMPONENT:
            self.vpe.append((self.t_boot_s, m.usec * 1e-6, int(getattr(m, "reset_counter", 0))))
        elif t == "TIMESYNC":
            key = f"{m.get_srcSystem()}:{comp} {'answer' if m.tc1 else 'request'}"
            self.timesync[key] = self.timesync.get(key, 0) + 1
        elif t == "GPS_RAW_INT" and comp == 1 and m.fix_type >= 3 and 0 < m.time_usec < 10**15:  # boot-stamped
            if not self.gps or self.gps[-1][0] != m.time_usec * 1e-6:
                self.gps.append((m.time_usec * 1e-6, m.lat * 1e-7, m.lon * 1e-7, m.vel * 1e-2))
        elif t == "GLOBAL_POSITION_INT" and comp == 1:
            self.relative_alt_m.append((m.time_boot_ms * 1e-3, m.relative_alt * 1e-3))

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if not k.startswith("_")}

    def texts(self, needle: str) -> list[tuple[float, str]]:
        return [(t, s) for t, s in self.statustext if needle.lower() in s.lower()]


class GroundStation:
    """The SERIAL0 link: a reader thread feeds a :class:`Recorder`; its methods set parameters, upload missions, arm."""

    def __init__(self, port: int, streams_hz: Mapping[int, float] | None = None) -> None:
        self.conn = connect(port)
        self.rec = Recorder()
        self._lock = threading.Lock()
        self._waiters: list[tuple[Callable[[Any], bool], list[Any], threading.Event]] = []
        self._mission: list[Any] | None = None
        self._stop = threading.Event()
        self.target = (1, 1)
        self._thread = threading.Thread(target=self._run, name="ardupilot-gcs", daemon=True)
        self._thread.start()
        self.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 30.0)
        rates = streams_hz or {ATTITUDE: 25.0, SIMSTATE: 25.0, SYSTEM_TIME: 2.0, EKF_STATUS_REPORT: 2.0,
                               MISSION_CURRENT: 2.0, GLOBAL_POSITION_INT: 5.0, GPS_RAW_INT: 5.0}  # fmt: skip
        self._rates = dict(rates)
        self.request_streams()

    def request_streams(self) -> None:
        for msg_id, hz in self._rates.items():
            self.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, wait=False)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError):
                time.sleep(0.05)
                continue
            if m is None or m.get_type() == "BAD_DATA":
                continue
            with self._lock:
                self.rec.on_message(m)
                for pred, box, ev in list(self._waiters):
                    if not ev.is_set() and pred(m):
                        box.append(m)
                        ev.set()
            mission = self._mission
            if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and mission and m.seq < len(mission):
                self.conn.mav.send(mission[m.seq])

    def wait_for(self, pred: Callable[[Any], bool], timeout_s: float) -> Any:
        """The first message from now on for which ``pred`` holds; raises TimeoutError (wall time)."""
        box: list[Any] = []
        ev = threading.Event()
        with self._lock:
            self._waiters.append((pred, box, ev))
        try:
            if not ev.wait(timeout_s):
                raise TimeoutError(f"no matching message in {timeout_s} s")
            return box[0]
        finally:
            with self._lock:
                self._waiters.remove((pred, box, ev))

    def command(self, cmd: int, *params: float, wait: bool = True, timeout_s: float = 5.0) -> int | None:
        """COMMAND_LONG to the autopilot; with ``wait`` its COMMAND_ACK result."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if not wait:
            self.conn.mav.command_long_send(*self.target, cmd, 0, *p)
            return None
        for _ in range(3):
            self.conn.mav.command_long_send(*self.target, cmd, 0, *p)
            try:
                ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout_s)
                return int(ack.result)
            except TimeoutError:
                continue
        raise TimeoutError(f"no COMMAND_ACK for command {cmd}")

    def set_param(self, name: str, value: float, timeout_s: float = 5.0) -> None:
        for _ in range(3):
            self.conn.mav.param_set_send(*self.target, name.encode(), float(value),
                                         mavutil.mavlink.MAV_PARAM_TYPE_REAL32)  # fmt: skip
            with contextlib.suppress(TimeoutError):
                self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout_s)
                return
        raise TimeoutError(f"parameter {name} not acknowledged")

    def upload_mission(self, items: Sequence[tuple], timeout_s: float = 60.0) -> None:
        """Upload (command, p1, p2, lat [deg], lon [deg], alt [m, relative]) items; item 0 is home (ignored)."""
        msgs = []
        for seq, (cmd, p1, p2, lat, lon, alt) in enumerate(items):
            msgs.append(self.conn.mav.mission_item_int_encode(
                *self.target, seq, mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, p1, p2, 0, 0,
                round(lat * 1e7), round(lon * 1e7), alt, mavutil.mavlink.MAV_MISSION_TYPE_MISSION))  # fmt: skip
        self._mission = msgs
        end, last = time.monotonic() + timeout_s, None
        try:
            while time.monotonic() < end:
                self.conn.mav.mission_count_send(*self.target, len(msgs), mavutil.mavlink.MAV_MISSION_TYPE_MISSION)
                try:
                    last = self.wait_for(lambda m: m.get_type() == "MISSION_ACK" and m.get_srcComponent() == 1, 10.0)
                except TimeoutError:
                    continue
                if last.type == mavutil.mavlink.MAV_MISSION_ACCEPTED:
                    return
                time.sleep(2.0)  # NO_SPACE until the autopilot has loaded its mission storage after boot
            raise TimeoutError(f"mission not accepted in {timeout_s} s (last answer {last})")
        finally:
            self._mission = None

    def set_mode(self, name: str) -> None:
        mode = self.conn.mode_mapping()[name]
        self.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def arm(self, timeout_s: float = 120.0, retry_s: float = 0.5) -> None:
        """Arm as soon as the prearm checks allow it (retried every ``retry_s`` of wall time, which the speed-up
        multiplies); raises TimeoutError with the last refusals."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0:
                return
            time.sleep(retry_s)
        raise TimeoutError(f"not armed in {timeout_s} s: {[s for _, s in self.rec.texts('arm')][-5:]}")

    def close(self) -> None:
        """Stop the reader and close the link; again, or after the SITL has gone, nothing more happens."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2)
        # pymavlink's TCP link, reconnecting after the SITL closed it, has no socket to close (AttributeError)
        with contextlib.suppress(AttributeError, OSError):
            self.conn.close()
