"""ArduPilot SITL in the loop: start and stop ArduPlane/ArduCopter SITL processes on free loopback ports, talk to
them as a ground station (parameters, missions, arming, truth from SIMSTATE) and score estimates against that truth.

The binaries come from ``../shared/ardupilot`` (or ``$ARDUPILOT_SITL_DIR``); :func:`find_binary` says why when they
are missing. Each SITL runs in its own scratch folder (it writes ``eeprom.bin``, ``logs/``, ``terrain/`` there) with
its parameter files given as ``--defaults``. Ports: instance ``-I N`` listens on TCP 5760/5762/5763 + 10·N (SERIAL0,
1, 2) and UDP 5501 + 10·N; :func:`free_instance` picks an N whose ports are all free. SERIAL0 is the ground station
(this module), SERIAL1 the companion (``SERIAL1_PROTOCOL 2``), SERIAL2 the camera driver (:mod:`sitl.ardupilot_camera`).

Truth: SIMSTATE has no timestamp. It is asked for at the same interval as ATTITUDE, so both leave in the same
stream bucket of one scheduler tick, and each SIMSTATE is stamped with the ``time_boot_ms`` of the autopilot's
ATTITUDE sent just before it (:class:`Recorder`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import score
from .procs import free_port, process

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

VEHICLES = {"plane": ("arduplane", "plane", "plane.parm"), "copter": ("arducopter", "+", "copter.parm")}
CANBERRA = (-35.363261, 149.165230, 584.0, 353.0)  # ArduPilot's autotest home: lat, lon [deg], alt [m], heading
COMPANION_COMPONENT = 197
ATTITUDE, SIMSTATE, SIM_STATE, SYSTEM_TIME, GLOBAL_POSITION_INT = 30, 164, 108, 2, 33
EKF_STATUS_REPORT, MISSION_CURRENT, HEARTBEAT = 193, 42, 0


class SitlUnavailableError(RuntimeError):
    """No ArduPilot SITL binary here; the message says where it was looked for."""


def sitl_dir() -> Path:
    env = os.environ.get("ARDUPILOT_SITL_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "ardupilot"


def find_binary(vehicle: str) -> Path:
    """The SITL executable of ``vehicle`` (plane, copter); raises :class:`SitlUnavailableError` saying why."""
    if vehicle not in VEHICLES:
        raise ValueError(f"vehicle {vehicle!r} is not one of {sorted(VEHICLES)}")
    exe = sitl_dir() / VEHICLES[vehicle][0]
    if not (exe.is_file() and os.access(exe, os.X_OK)):
        raise SitlUnavailableError(f"no ArduPilot SITL executable at {exe} (set ARDUPILOT_SITL_DIR)")
    return exe


def write_params(path: Path, params: Mapping[str, float]) -> Path:
    """A parameter file (``NAME VALUE`` per line) as ``--defaults`` reads it."""
    path.write_text("".join(f"{k} {v!r}\n" for k, v in params.items()))  # repr: :g would round 1835006 to 1.83501e+06
    return path


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_instance(first: int = 1, last: int = 200) -> int:
    """An instance number whose TCP serial ports and UDP RC port are all free for now."""
    for n in range(first, last):
        tcp = [5760 + 10 * n + k for k in (0, 2, 3)]
        if all(_port_free(p, socket.SOCK_STREAM) for p in tcp) and _port_free(5501 + 10 * n, socket.SOCK_DGRAM):
            return n
    raise RuntimeError(f"no free ArduPilot SITL instance in {first}..{last - 1}")


@dataclass
class Sitl:
    """A running SITL: its process, instance and the TCP ports of its serial ports."""

    proc: subprocess.Popen
    vehicle: str
    instance: int
    workdir: Path

    def port(self, serial: int) -> int:
        return 5760 + 10 * self.instance + (0, 2, 3)[serial]


@contextlib.contextmanager
def run_sitl(
    vehicle: str,
    workdir: Path,
    params: Mapping[str, float],
    speedup: float = 1.0,
    home: Sequence[float] = CANBERRA,
) -> Iterator[Sitl]:
    """Start the SITL of ``vehicle`` in ``workdir`` with its autotest defaults plus ``params``; stopped on exit."""
    exe = find_binary(vehicle)
    _, model, defaults = VEHICLES[vehicle]
    workdir.mkdir(parents=True, exist_ok=True)
    extra = write_params(workdir / "extra.parm", params)
    n = free_instance()
    args = [str(exe), "--model", model, "--speedup", f"{speedup:g}", f"-I{n}",
            "--home", ",".join(f"{x:.7f}" for x in home), "--defaults", f"{sitl_dir() / defaults},{extra}",
            "--sim-address=127.0.0.1", "--serial0", "tcp:0", "--serial1", "tcp:2", "--serial2", "tcp:3"]  # fmt: skip
    with process(args, workdir / "sitl.log", cwd=workdir) as p:
        s = Sitl(p, vehicle, n, workdir)
        _wait_listening(s, timeout_s=30.0)
        yield s


def _wait_listening(s: Sitl, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if s.proc.poll() is not None:
            raise RuntimeError(f"ArduPilot SITL exited ({s.proc.returncode}); see {s.workdir / 'sitl.log'}")
        if not _port_free(s.port(0), socket.SOCK_STREAM):
            return
        time.sleep(0.1)
    raise RuntimeError(f"ArduPilot SITL did not listen on {s.port(0)} within {timeout_s} s")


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
                               MISSION_CURRENT: 2.0, GLOBAL_POSITION_INT: 5.0}  # fmt: skip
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
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()


# ---- missions ---------------------------------------------------------------------------------------------------

NAV_WAYPOINT, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF, DO_JUMP = 16, 19, 21, 22, 177


def offset(home: Sequence[float], north_m: float, east_m: float) -> tuple[float, float]:
    """(lat, lon) [deg] of a point north/east of home (flat Earth: missions span a few km)."""
    lat = home[0] + math.degrees(north_m / 6378137.0)
    return lat, home[1] + math.degrees(east_m / (6378137.0 * math.cos(math.radians(home[0]))))


def plane_mission(home: Sequence[float] = CANBERRA, alt_m: float = 60.0, laps: int = 2,
                  lap_m: tuple[float, float] = (1200.0, 500.0)) -> list[tuple]:  # fmt: skip
    """Take off north, fly ``laps`` of a ``lap_m`` (north × east) rectangle from 300 m south of home (long straight
    legs, four 90° turns), then land back on the runway from the south."""
    length, width = lap_m
    pts = [(length - 300.0, 0.0), (length - 300.0, width), (-300.0, width), (-300.0, 0.0)]
    items: list[tuple] = [(NAV_WAYPOINT, 0, 0, home[0], home[1], 0.0),
                          (NAV_TAKEOFF, 12, 0, *offset(home, 200, 0), alt_m)]  # fmt: skip
    first = len(items)
    items += [(NAV_WAYPOINT, 0, 0, *offset(home, n, e), alt_m) for n, e in pts]
    if laps > 1:
        items.append((DO_JUMP, first, laps - 1, 0.0, 0.0, 0.0))
    items.append((NAV_WAYPOINT, 0, 0, *offset(home, -500, 0), 30.0))
    items.append((NAV_LAND, 0, 0, *offset(home, 300, 0), 0.0))
    return items


def copter_mission(home: Sequence[float] = CANBERRA, alt_m: float = 20.0, side_m: float = 100.0,
                   hover_s: tuple[float, float] = (15.0, 10.0)) -> list[tuple]:  # fmt: skip
    """Take off to ``alt_m``, hover ``hover_s[0]``, fly a square (with WP_YAW_BEHAVIOR 0 the nose stays put, so two
    legs are sideways and one backwards), hover ``hover_s[1]`` and land."""
    items: list[tuple] = [(NAV_WAYPOINT, 0, 0, home[0], home[1], 0.0), (NAV_TAKEOFF, 0, 0, home[0], home[1], alt_m),
                          (NAV_LOITER_TIME, hover_s[0], 0, home[0], home[1], alt_m)]  # fmt: skip
    for n, e in [(side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)]:
        items.append((NAV_WAYPOINT, 0, 0, *offset(home, n, e), alt_m))
    items.append((NAV_LOITER_TIME, hover_s[1], 0, home[0], home[1], alt_m))
    items.append((NAV_LAND, 0, 0, home[0], home[1], 0.0))
    return items


# ---- scoring ----------------------------------------------------------------------------------------------------


def truth_arrays(rec: Recorder) -> tuple[np.ndarray, np.ndarray]:
    """(t, euler) of the SIMSTATE truth, t strictly increasing (repeats of one stamp dropped)."""
    a = np.array([r[:4] for r in rec.truth], float).reshape(-1, 4)
    keep = np.concatenate([[True], np.diff(a[:, 0]) > 0]) if len(a) else np.zeros(0, bool)
    return a[keep, 0], a[keep, 1:4]


def score_attitude(rec: Recorder, which: str, after_s: float, end_s: float = math.inf) -> dict[str, Any]:
    """Roll/pitch/yaw RMS and max |yaw| of ``which`` ("autopilot" or "companion") vs truth over [after, end]."""
    rows = rec.autopilot_att if which == "autopilot" else rec.companion_att
    est = np.array(rows, float).reshape(-1, 4)
    t_tr, e_tr = truth_arrays(rec)
    if not len(t_tr):
        est = est[:0]
    est = est[(est[:, 0] >= max(after_s, t_tr[0] if len(t_tr) else 0.0)) & (est[:, 0] <= min(end_s, t_tr[-1]))]
    truth = score.interp_euler(t_tr, e_tr, est[:, 0]) if len(est) else np.zeros((0, 3))
    err = score.attitude_errors_deg(est[:, 1:4], truth)
    out = score.attitude_summary(est[:, 0], err, after_s)
    out["roll_pitch_abs_max_deg"] = float(np.max(np.abs(err[:, :2]))) if len(err) else None
    return out


# ---- one flight ---------------------------------------------------------------------------------------------------

COMMON_PARAMS: dict[str, float] = {
    "SERIAL1_PROTOCOL": 2,  # the companion, MAVLink 2
    "SERIAL2_PROTOCOL": 2,  # the camera driver (truth for the camera model)
    # SITL paces every serial port at its baud rate (in sim time) and drops stream messages beyond it: at the
    # default 57600 the camera's 50 Hz ATTITUDE + SIM_STATE lost whole seconds, so all three run at 921600.
    "SERIAL0_BAUD": 921, "SERIAL1_BAUD": 921, "SERIAL2_BAUD": 921,
    "LOG_BACKEND_TYPE": 0,  # no DataFlash logs: disk and CPU on a shared machine
    "EK2_ENABLE": 0,  # plane.parm enables EKF2 next to EKF3; AHRS uses EKF3 (AHRS_EKF_TYPE 3)
}
VEHICLE_PARAMS: dict[str, dict[str, float]] = {
    "plane": {"SCHED_LOOP_RATE": 200},  # 50 Hz by default caps RAW_IMU below the 100 Hz the companion asks for
    "copter": {"AUTO_OPTIONS": 3, "WP_YAW_BEHAVIOR": 0},  # arm and take off in AUTO; the nose stays put (sideways legs)
}
# Configuration 3: no compass, EKF3 yaw from the companion's VISION_POSITION_ESTIMATE. Source set 1 (the flight):
# position and velocity from GPS, height from the barometer, yaw from ExternalNav, so EKF3 takes only the yaw of
# our message and never fuses our GPS-derived position a second time. Source set 2 (take-off, until the companion's
# yaw is usable): the same with EKF3's own GSF yaw; the ground station switches sets (MAV_CMD_SET_EKF_SOURCE_SET).
EXTNAV_PARAMS: dict[str, float] = {
    "COMPASS_USE": 0, "COMPASS_USE2": 0, "COMPASS_USE3": 0, "COMPASS_ENABLE": 0,
    "VISO_TYPE": 1,
    "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 3, "EK3_SRC1_POSZ": 1, "EK3_SRC1_VELZ": 3, "EK3_SRC1_YAW": 6,
    "EK3_SRC2_POSXY": 3, "EK3_SRC2_VELXY": 3, "EK3_SRC2_POSZ": 1, "EK3_SRC2_VELZ": 3, "EK3_SRC2_YAW": 8,
    # Every arming check but VISION (bit 18, "VisOdom: not healthy"): our estimate exists only once we move.
    "ARMING_CHECK": (1 << 21) - 2 - (1 << 18),
}  # fmt: skip
MAV_CMD_SET_EKF_SOURCE_SET = 42007
# ArduPilot stamps GPS_RAW_INT with the boot time its driver took the fix in (time_usec ≪ UNIX time), and the SITL's
# receiver (SIM_GPS1_LAG_MS 100, 5 Hz) measured the position that long before: matched along the SIMSTATE track
# in straight flight, every fix lies on the truth 68 ms (±2 ms) before its stamp, 164 ms before it arrives.
SITL_GPS_DELAY_S = 0.068


@dataclass
class FlightPlan:
    vehicle: str  # "plane" or "copter"
    extnav: bool = False  # configuration 3 (else 1 + 2: EKF3 with its compass, the companion listening)
    speedup: float = 4.0
    laps: int = 1  # plane: rectangles flown
    lap_m: tuple[float, float] = (1200.0, 500.0)  # plane: the rectangle, north × east
    box_m: float = 100.0  # copter: the square's side
    hover_s: tuple[float, float] = (15.0, 10.0)  # copter: the hovers before and after the square
    camera: bool = True
    restart_companion_at_s: float | None = None  # SIGKILL the companion at this boot time [s], start a new one
    max_wall_s: float = 600.0
    landing_speedup: float | None = None  # plane: the speed-up from the start of the landing (after the scored part)
    gps_delay_s: float = SITL_GPS_DELAY_S  # the companion's gps.delay_s
    params: dict[str, float] = field(default_factory=dict)  # more parameters, last word


EKF_POS_HORIZ_ABS = 16


def hand_takeoff(gcs: GroundStation, say: Callable[[str], None], alt_m: float = 15.0, timeout_s: float = 120.0) -> None:
    """A copter without a compass: EKF3 has no yaw on the ground, so no position and no AUTO. Arm in ALT_HOLD,
    climb on RC override, fly forward and back (the accelerations let EKF3's GSF find the yaw, and the companion
    its heading from the course) until EKF3 reports an absolute horizontal position, then hand over to AUTO."""
    rec = gcs.rec

    def rc(roll: int = 1500, pitch: int = 1500, throttle: int = 1500) -> None:
        gcs.conn.mav.rc_channels_override_send(*gcs.target, roll, pitch, throttle, 1500, 0, 0, 0, 0)

    gcs.set_mode("ALT_HOLD")
    gcs.arm()
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not (rec.relative_alt_m and rec.relative_alt_m[-1][1] >= alt_m):
        rc(throttle=1800)
        time.sleep(0.1)
    say(f"climbed to {alt_m} m at {rec.t_boot_s:.1f} s")
    t0 = rec.t_boot_s
    while time.monotonic() < end and not (rec.ekf_flags and rec.ekf_flags[-1][1] & EKF_POS_HORIZ_ABS):
        rc(pitch=1300 if int((rec.t_boot_s - t0) // 8.0) % 2 == 0 else 1700)  # 8 s forward, 8 s back (sim time)
        time.sleep(0.1)
    for _ in range(5):
        rc()
        time.sleep(0.1)
    if not (rec.ekf_flags and rec.ekf_flags[-1][1] & EKF_POS_HORIZ_ABS):
        raise TimeoutError(f"EKF3 had no horizontal position in {timeout_s} s of hand flying")
    gcs.set_mode("AUTO")
    gcs.conn.mav.rc_channels_override_send(*gcs.target, 0, 0, 0, 0, 0, 0, 0, 0)  # 0: back to the RC input
    say(f"EKF3 position at {rec.t_boot_s:.1f} s, AUTO")


def companion_cmd(link_port: int, zenoh_port: int, workdir: Path, vehicle: str = "plane",
                  gps_delay_s: float = SITL_GPS_DELAY_S) -> list[str]:  # fmt: skip
    """``companion run`` on the SITL's SERIAL1, its state (persisted parameters, reset_counter) in ``workdir``,
    configured as the README says for the vehicle (a multirotor never takes its course for its heading) and for
    the receiver (``gps.delay_s``: the fix's age at its GPS_RAW_INT stamp)."""
    exe = Path(sys.executable).parent / "companion"
    base = [str(exe)] if exe.exists() else [sys.executable, "-m", "companion.cli"]
    conf = workdir / "companion.toml"
    text = f"state_directory = {json.dumps(str(workdir / 'state'))}\n\n[gps]\ndelay_s = {gps_delay_s!r}\n"
    if vehicle == "copter":
        text += "\n[filter.heading]\nfrom_course = false\n"
    conf.write_text(text)
    return [*base, "run", "--config", str(conf), "--link", f"tcp:127.0.0.1:{link_port}", "--zenoh-listen",
            f"tcp/127.0.0.1:{zenoh_port}", "--no-record", "--health-file", str(workdir / "health.json")]  # fmt: skip


def camera_cmd(port: int, zenoh_port: int, home: Sequence[float]) -> list[str]:
    return [sys.executable, "-m", "sitl.ardupilot_camera", "--port", str(port), "--zenoh-connect",
            f"tcp/127.0.0.1:{zenoh_port}", "--home=" + ",".join(f"{x:.7f}" for x in home[:3])]  # fmt: skip


def fly(plan: FlightPlan, workdir: Path, home: Sequence[float] = CANBERRA,
        progress: Callable[[str], None] | None = None) -> Recorder:  # fmt: skip
    """Fly ``plan`` to the end of its mission (disarmed after landing) and return what the ground station heard."""
    say = progress or (lambda _s: None)
    params = {**COMMON_PARAMS, **VEHICLE_PARAMS[plan.vehicle], **(EXTNAV_PARAMS if plan.extnav else {}), **plan.params}
    if plan.vehicle == "plane":
        mission = plane_mission(home, laps=plan.laps, lap_m=plan.lap_m)
    else:
        mission = copter_mission(home, side_m=plan.box_m, hover_s=plan.hover_s)
    with contextlib.ExitStack() as stack:
        s = stack.enter_context(run_sitl(plan.vehicle, workdir / "sitl", params, plan.speedup, home))
        # The companion and the camera first: they take seconds of wall time to import and start, while the SITL
        # boots (GPS lock, EKF3 checks) in sim time.
        zport = free_port(socket.SOCK_STREAM)
        comp_cmd = companion_cmd(s.port(1), zport, workdir, plan.vehicle, plan.gps_delay_s)
        comp = stack.enter_context(process(comp_cmd, workdir / "companion.log"))
        if plan.camera:
            env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
            stack.enter_context(process(camera_cmd(s.port(2), zport, home), workdir / "camera.log", env=env))
        gcs = GroundStation(s.port(0))
        stack.callback(gcs.close)
        if plan.extnav:
            gcs.command(MAV_CMD_SET_EKF_SOURCE_SET, 2)
        gcs.upload_mission(mission)
        gcs.rec.mission_cmds = [int(it[0]) for it in mission]
        say("mission uploaded")
        rec = gcs.rec
        if not rec.companion_heartbeat:  # the companion listens from before take-off
            gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == COMPANION_COMPONENT, 90.0)
        say(f"companion heard at {rec.t_boot_s:.1f} s")
        if plan.vehicle == "copter" and plan.extnav:
            hand_takeoff(gcs, say)
        else:
            gcs.set_mode("AUTO")
            gcs.arm()
        say(f"armed at {rec.t_boot_s:.1f} s")
        if plan.vehicle == "plane":
            gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START, 0, 0)
        switched = restarted = sped_up = landing = False
        land_seq = rec.mission_cmds.index(NAV_LAND)
        rc_before: int | None = None
        end = time.monotonic() + plan.max_wall_s
        while time.monotonic() < end:
            time.sleep(0.2)
            if plan.extnav and not switched and any(st == 4 for _, st, _ in rec.companion_heartbeat):
                gcs.command(MAV_CMD_SET_EKF_SOURCE_SET, 1)
                switched = True
                rec.statustext.append((rec.t_boot_s, "test: EKF source set 1 (yaw from ExternalNav)"))
            if not restarted and rec.t_boot_s >= (plan.restart_companion_at_s or math.inf):
                # A crash and a systemd-style restart: SIGKILL, then a new process at once. The new process takes
                # seconds of wall time to import and start, which the speed-up would multiply: real time until
                # its estimates are back.
                restarted = True
                gcs.set_param("SIM_SPEEDUP", 1)
                os.killpg(comp.pid, signal.SIGKILL)
                comp.wait()
                rec.restart_s = rec.t_boot_s
                rec.statustext.append((rec.t_boot_s, "test: companion killed and restarted"))
                log = workdir / "companion-restarted.log"
                comp = stack.enter_context(process(comp_cmd, log))
                rc_before = rec.vpe[-1][2] if rec.vpe else None
            if restarted and not sped_up and rec.vpe and rec.vpe[-1][2] != rc_before:
                sped_up = True
                gcs.set_param("SIM_SPEEDUP", plan.speedup)
            if plan.landing_speedup and not landing and rec.mission_seq and rec.mission_seq[-1][1] >= land_seq:
                landing = True  # the plane's scored window ends here (flight_window)
                gcs.set_param("SIM_SPEEDUP", plan.landing_speedup)
            if rec.modes and rec.modes[-1][2] is False and any(a for _, _, a in rec.modes):
                say(f"disarmed at {rec.t_boot_s:.1f} s")
                break
        else:
            raise TimeoutError(f"the mission did not end in {plan.max_wall_s} s (boot time {rec.t_boot_s:.1f} s)")
        return rec


def flight_window(rec: Recorder, vehicle: str, after_arm_s: float = 60.0) -> tuple[float, float]:
    """The scored window [arm + after_arm_s, end]: the end is the start of the landing (the mission reaching its
    NAV_LAND item) for a plane (its flare and roll-out are not the cruise we compare), touch-down for a copter."""
    t_arm = next((t for t, _, armed in rec.modes if armed), math.nan)
    land_seq = rec.mission_cmds.index(NAV_LAND) if NAV_LAND in rec.mission_cmds else math.inf
    t_land = next((t for t, q in rec.mission_seq if q >= land_seq), rec.t_boot_s)
    if vehicle == "copter":
        t_land = next((t for t, h in rec.relative_alt_m if t > t_land and h < 0.5), rec.t_boot_s)
    return t_arm + after_arm_s, t_land


def _segments(rec: Recorder, cmd: int) -> list[tuple[float, float]]:
    """Boot-time spans during which the mission's current item had command ``cmd``."""
    out, seq = [], [*rec.mission_seq, (rec.t_boot_s, -1)]
    for (t0, q), (t1, _) in itertools.pairwise(seq):
        if 0 <= q < len(rec.mission_cmds) and rec.mission_cmds[q] == cmd:
            out.append((t0, t1))
    return out


def vpe_spacing_ms(rec: Recorder) -> float | None:
    """The smallest interval between the companion's VISION_POSITION_ESTIMATE stamps [ms] (EKF3 drops samples
    < 20 ms apart), within each reset_counter."""
    gaps = []
    for rc in {r for _, _, r in rec.vpe}:
        us = np.sort([u for _, u, r in rec.vpe if r == rc])
        gaps += np.diff(us).tolist()
    return 1e3 * min(gaps) if gaps else None


def _vpe_back_s(rec: Recorder) -> float | None:
    """From the restart to the first VISION_POSITION_ESTIMATE of the new process (a new reset_counter) [s]."""
    if rec.restart_s is None:
        return None
    old = {r for t, _, r in rec.vpe if t <= rec.restart_s}
    return next((t - rec.restart_s for t, _, r in rec.vpe if t > rec.restart_s and r not in old), None)


def summarize(rec: Recorder, vehicle: str, after_arm_s: float = 60.0) -> dict[str, Any]:
    """EKF3's and the companion's attitude errors over :func:`flight_window`, and what the autopilot said."""
    lo, hi = flight_window(rec, vehicle, after_arm_s)
    bad = ("bad ahrs", "ext nav", "failsafe", "lane switch", "switched to", "yaw reset", "emergency", "visodom")
    t_arm = next((t for t, _, armed in rec.modes if armed), math.nan)
    t_air = next((t for t, h in rec.relative_alt_m if t > t_arm and h > 1.0), None)
    t_active = next((t for t, st, _ in rec.companion_heartbeat if st == 4), None)
    t_usable = math.inf if t_active is None else t_active
    hover = [score_attitude(rec, "companion", max(a, t_usable), b) for a, b in _segments(rec, NAV_LOITER_TIME)]
    return {
        "window_s": [lo, hi],
        "autopilot": score_attitude(rec, "autopilot", lo, hi),
        "companion": score_attitude(rec, "companion", lo, hi),
        "autopilot_texts": [f"{t:.1f} {s}" for t, s in rec.statustext if any(b in s.lower() for b in bad)],
        "armed_s": t_arm,
        "airborne_s": t_air,
        "companion_active_s": t_active,
        "heading_after_takeoff_s": None if t_air is None or t_active is None else t_active - t_air,
        "hover": hover,
        "vpe_min_spacing_ms": vpe_spacing_ms(rec),
        "vpe_reset_counters": sorted({r for _, _, r in rec.vpe}),
        "restart_s": rec.restart_s,
        "vpe_back_after_restart_s": _vpe_back_s(rec),
        "timesync": rec.timesync,
        "landed": bool(rec.modes and not rec.modes[-1][2]),
    }


def comparison_table(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    """A Markdown table of (label, attitude summary) rows: roll, pitch, yaw RMS and max |yaw| [deg]."""
    def f(x: float | None) -> str:
        return "–" if x is None else f"{x:.2f}°"

    out = ["| | roll RMS | pitch RMS | yaw RMS | yaw max |", "|---|---|---|---|---|"]
    for label, a in rows:
        out.append(f"| {label} | {f(a['roll_rms_deg'])} | {f(a['pitch_rms_deg'])} | {f(a['yaw_rms_deg'])} "
                   f"| {f(a['yaw_abs_max_deg'])} |")  # fmt: skip
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m sitl.ardupilot", description="Fly ArduPilot SITL with the companion.")
    p.add_argument("--vehicle", choices=sorted(VEHICLES), default="plane")
    p.add_argument("--extnav", action="store_true", help="configuration 3: compass off, EKF3 yaw from the companion")
    p.add_argument("--compare", action="store_true",
                   help="fly configurations 1 + 2 and then 3 with --vehicle and print the comparison")  # fmt: skip
    p.add_argument("--laps", type=int, default=1)
    p.add_argument("--speedup", type=float, default=4.0)
    p.add_argument("--no-camera", action="store_true")
    p.add_argument("--restart-at", type=float, default=None, metavar="S", help="SIGKILL + restart the companion")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    rows = []
    for extnav in (False, True) if a.compare else (a.extnav,):
        plan = FlightPlan(a.vehicle, extnav, a.speedup, a.laps, camera=not a.no_camera,
                          restart_companion_at_s=a.restart_at)
        out = a.out / ("extnav" if extnav else "compass") if a.compare else a.out
        out.mkdir(parents=True, exist_ok=True)
        rec = fly(plan, out, progress=print)
        (out / "recorder.json").write_text(json.dumps(rec.to_json()))
        summary = summarize(rec, a.vehicle)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        print(json.dumps(summary, indent=1))
        if extnav:
            rows.append(("(3) EKF3, compass off, yaw from the companion", summary["autopilot"]))
        else:
            rows += [("(1) EKF3 with its compass", summary["autopilot"]), ("(2) companion", summary["companion"])]
    print(comparison_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
