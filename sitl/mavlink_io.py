"""MAVLink side of the mock autopilot: opening a link, pacing sim time by the wall clock, writing frames, and the
one place where the simulator's SI quantities become MAVLink units."""

from __future__ import annotations

import math
import os
import select
import socket
import time
from collections.abc import Callable
from typing import Any

os.environ["MAVLINK20"] = "1"  # pymavlink picks its wire protocol from the environment when the dialect loads
from pymavlink import mavutil

from companion.adapters.mavlink_io import check_link_url
from companion.nav.earth import G0_MPS2  # RAW_IMU's mG

mavutil.set_dialect("ardupilotmega")  # reloads the v2 module if mavutil was imported earlier without MAVLINK20
mavlink: Any = mavutil.mavlink

SYSID, COMPID = 1, 1  # as ArduPilot
DEFAULT_LINK = "udpout:127.0.0.1:14550"
FAKE_EPOCH_US = 1_704_067_200_000_000  # 2024-01-01T00:00:00Z: SYSTEM_TIME's Unix time at sim time 0
_PEER_FIRST = ("udpin:", "udp:", "tcpin:")  # links that can only write once a peer has shown up

Link = Any  # a pymavlink mavfile


class LinkError(Exception):
    """A link URL that cannot be opened; the message is one line for the user."""


def open_link(url: str, baud: int = 921600, sysid: int = SYSID) -> Link:
    """Open a pymavlink link speaking MAVLink 2 as ``sysid`` (default 1) / compid 1; raises LinkError with a
    one-line reason."""
    try:
        check_link_url(url)  # the same URL rules as the companion's own links
    except ValueError as e:
        raise LinkError(str(e)) from None
    try:
        conn = mavutil.mavlink_connection(
            url, source_system=sysid, source_component=COMPID, baud=baud, dialect="ardupilotmega", retries=3
        )
    except Exception as e:  # socket, serial or pymavlink errors: all are the user's link
        raise LinkError(f"cannot open link {url!r}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    if getattr(conn, "WIRE_PROTOCOL_VERSION", "") != "2.0":
        raise LinkError("pymavlink did not load its MAVLink 2 dialect")
    if hasattr(conn, "port") and isinstance(conn.port, socket.socket) and conn.port.type == socket.SOCK_DGRAM:
        conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    return conn


def needs_peer(url: str) -> bool:
    return url.startswith(_PEER_FIRST)


def has_peer(conn: Link) -> bool:
    """A udpin/tcpin link has heard from (or accepted) a peer, so writes reach someone."""
    if isinstance(conn, mavutil.mavtcpin):
        return conn.port is not None
    return bool(getattr(conn, "clients", None))


def stream_closed(conn: Link) -> str | None:
    """'tcpin' or 'tcp' when the TCP peer has closed (pymavlink would read the dead socket forever), else None."""
    sock = getattr(conn, "port", None)
    if not isinstance(sock, socket.socket) or sock.type != socket.SOCK_STREAM:
        return None
    try:
        closed = sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return None
    except OSError:
        closed = True
    if not closed:
        return None
    if not isinstance(conn, mavutil.mavtcpin):
        return "tcp"
    sock.close()  # back to listening: pymavlink accepts the next client on its next recv
    conn.port, conn.fd = None, conn.listen.fileno()
    return "tcpin"


class Pacer:
    """Sim time → wall deadline t0 + t/speedup, absolute so that waits never accumulate drift; speedup 0 = unpaced."""

    def __init__(self, speedup: float) -> None:
        self.speedup = float(speedup)
        self.t0 = time.monotonic()

    def start(self) -> None:
        self.t0 = time.monotonic()

    def deadline(self, sim_t_s: float) -> float:
        return self.t0 + sim_t_s / self.speedup if self.speedup > 0 else -math.inf

    def wait(self, sim_t_s: float, conn: Link, poll: Callable[[], int], stopped: Callable[[], bool]) -> None:
        """Serve the link (``poll`` drains it) until the wall clock reaches sim time ``sim_t_s``."""
        deadline = self.deadline(sim_t_s)
        while True:
            poll()
            now = time.monotonic()
            if now >= deadline or stopped():
                return
            fd = getattr(conn, "fd", None)
            if fd is None:
                time.sleep(min(deadline - now, 1e-3))
            else:
                select.select([fd], [], [], deadline - now)  # wakes at once for input: receive stamps stay honest


class Writer:
    """Packs and writes frames itself so that a frame can be written twice, held back or corrupted (faults)."""

    def __init__(self, conn: Link) -> None:
        self.conn, self.mav = conn, conn.mav
        self.sent: dict[str, int] = {}

    def pack(self, msg: Any, count: bool = True) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256  # what MAVLink.send would do
        if count:
            self.sent[msg.get_type()] = self.sent.get(msg.get_type(), 0) + 1
        return buf

    def write(self, buf: bytes, copies: int = 1) -> None:
        for _ in range(copies):
            self.conn.write(buf)

    def send(self, msg: Any, copies: int = 1) -> bytes:
        buf = self.pack(msg)
        self.write(buf, copies)
        return buf


def flip_crc(frame: bytes) -> bytes:
    """The frame with both CRC bytes inverted (unsigned MAVLink 2: the CRC is the last two bytes)."""
    return frame[:-2] + bytes(b ^ 0xFF for b in frame[-2:])


def _i16(x: float) -> int:
    return max(-32768, min(32767, round(x)))


def _deg_e7(rad: float) -> int:
    return round(math.degrees(rad) * 1e7)


def imu_message(mav: Any, kind: str, boot_us: int, accel_mps2: Any, gyro_rps: Any) -> Any:
    """RAW_IMU / SCALED_IMU as ArduPilot sends them (mG, mrad/s, int16) or HIGHRES_IMU as PX4 (SI floats)."""
    a, g = [float(v) for v in accel_mps2], [float(v) for v in gyro_rps]
    if kind == "highres":
        return mav.highres_imu_encode(boot_us, *a, *g, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0b111111)
    ia, ig = [_i16(v / G0_MPS2 * 1000.0) for v in a], [_i16(v * 1000.0) for v in g]
    if kind == "scaled":
        return mav.scaled_imu_encode(boot_us // 1000, *ia, *ig, 0, 0, 0)
    return mav.raw_imu_encode(boot_us, *ia, *ig, 0, 0, 0, 0)


def gps_raw_int(mav: Any, boot_us: int, fix: Any) -> Any:
    """GPS_RAW_INT of a 3D fix (a :class:`companion.nav.types.GpsFix`) with the MAVLink 2 accuracy extensions."""
    vn, ve = float(fix.vel_n_mps[0]), float(fix.vel_n_mps[1])
    cog = round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000
    alt_mm = round(fix.alt_m * 1000.0)  # the sim has no geoid: MSL and ellipsoid heights coincide
    acc = (fix.h_acc_m, fix.v_acc_m, fix.vel_acc_mps)
    eph, epv = (65535 if a is None else min(65534, round(a * 100.0)) for a in acc[:2])  # cm; UINT16_MAX: unknown
    h_acc, v_acc, vel_acc = (0 if a is None else round(a * 1000.0) for a in acc)  # mm, mm/s; 0: unknown
    return mav.gps_raw_int_encode(
        boot_us, fix.fix_type, _deg_e7(fix.lat_rad), _deg_e7(fix.lon_rad), alt_mm, eph, epv,
        min(65534, round(math.hypot(vn, ve) * 100.0)), cog, fix.num_sats, alt_mm, h_acc, v_acc, vel_acc,
    )  # fmt: skip


def gps_nofix(mav: Any, boot_us: int) -> Any:
    """GPS_RAW_INT of a receiver without a fix (unknowns as the spec's UINT16_MAX)."""
    return mav.gps_raw_int_encode(boot_us, 0, 0, 0, 0, 65535, 65535, 65535, 65535, 0)


AUTOPILOTS = {"ardupilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, "px4": mavlink.MAV_AUTOPILOT_PX4}


def heartbeat(mav: Any, autopilot: str = "ardupilot", multirotor: bool = False) -> Any:
    """The vehicle's HEARTBEAT, announcing ArduPilot (custom mode 10 = Plane AUTO, or 3 = Copter AUTO for a
    quadrotor) or PX4 (custom mode: main mode AUTO = 4 in bits 16–23, sub mode MISSION = 4 in bits 24–31)."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # flying
    mode = (3 if multirotor else 10) if autopilot == "ardupilot" else (4 << 16) | (4 << 24)
    kind = mavlink.MAV_TYPE_QUADROTOR if multirotor else mavlink.MAV_TYPE_FIXED_WING
    return mav.heartbeat_encode(kind, AUTOPILOTS[autopilot], base, mode, mavlink.MAV_STATE_ACTIVE)


def system_time(mav: Any, sim_us: int, boot_us: int) -> Any:
    return mav.system_time_encode(FAKE_EPOCH_US + sim_us, boot_us // 1000)


def attitude(mav: Any, boot_us: int, euler_rad: Any, rates_rps: Any) -> Any:
    return mav.attitude_encode(boot_us // 1000, *(float(x) for x in euler_rad), *(float(x) for x in rates_rps))


def simstate(mav: Any, euler_rad: Any, f_b_mps2: Any, omega_b_rps: Any, lat_rad: float, lon_rad: float) -> Any:
    """SIMSTATE as ArduPilot's simulator fills it: truth attitude, specific force, body rates, position."""
    f = [float(x) for x in (*euler_rad, *f_b_mps2, *omega_b_rps)]
    return mav.simstate_encode(*f, _deg_e7(lat_rad), _deg_e7(lon_rad))


def gps_global_origin(mav: Any, origin_e7: tuple[int, int, int], boot_us: int) -> Any:
    return mav.gps_global_origin_encode(*origin_e7, boot_us)


def origin_e7(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[int, int, int]:
    """(lat degE7, lon degE7, alt mm) as GPS_GLOBAL_ORIGIN carries the origin."""
    return _deg_e7(lat_rad), _deg_e7(lon_rad), round(alt_m * 1000.0)


def origin_rad(e7: tuple[int, int, int]) -> tuple[float, float, float]:
    return math.radians(e7[0] * 1e-7), math.radians(e7[1] * 1e-7), e7[2] * 1e-3


def command_ack(mav: Any, command: int, result: int, target: tuple[int, int]) -> Any:
    return mav.command_ack_encode(command, result, 0, 0, *target)


def write_tlog(path: Any, sim: Any, extra: Callable[[Any, int, int], list] | None = None) -> int:
    """A simulated flight as a tlog (8-byte big-endian µs timestamp + MAVLink 2 frame, as MAVProxy and QGroundControl
    write them): HEARTBEAT, then RAW_IMU and GPS_RAW_INT in arrival order. ``extra(enc, n, t_us)``: more messages
    after the ``n``-th RAW_IMU (stamped ``t_us``), e.g. an autopilot's telemetry. Returns the number of RAW_IMU."""
    import struct

    enc = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
    n = 0
    with open(path, "wb") as f:
        f.write(struct.pack(">Q", 0) + heartbeat(enc).pack(enc))
        for t, kind, x in sim.events():
            t_us = round(t * 1e6)
            if kind == sim.IMU:
                m = imu_message(enc, "raw", t_us, x.dvel_b_mps / x.dt_s, x.dtheta_b_rad / x.dt_s)
                n += 1
            elif kind == sim.GPS:
                m = gps_raw_int(enc, t_us, x)
            else:
                continue
            f.write(struct.pack(">Q", t_us) + m.pack(enc))
            if extra is not None and kind == sim.IMU:
                for e in extra(enc, n, t_us):
                    f.write(struct.pack(">Q", t_us) + e.pack(enc))
    return n
