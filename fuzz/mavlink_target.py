"""Fuzz target 1: bytes on the autopilot link → pymavlink parser → ``CompanionService.handle`` → ingest adapters →
Navigator/filter, with the ground-station hooks (PARAM_SET, COMMAND_LONG, ... addressed to component 197) bound.

The service reads a :class:`MemLink` (a pymavlink ``mavfile`` over a byte buffer) through its own
``link.read_available``, exactly as it reads a TCP or serial link. A :class:`Program` is a list of :class:`Op`: raw
byte soup, frames that look like MAVLink but are not, any dialect message with a random payload and a valid CRC,
and structurally valid frames of the messages the service acts on, with adversarial field values and timestamps
(NaN, ±inf, float32 extremes, integer extremes, time repeated, going back a little or a lot, jumping ahead,
one sample stamped off the stream's clock, one spike just inside the absurd limits on every axis),
optionally damaged (a flipped byte, a cut, a duplicate, garbage before it, MAVLink 1 framing, a signature block).
Each program starts from a fresh copy of a template service: cold (nothing heard yet) or warm (6 s of the paper
flight behind it: autopilot known, filter initialized, origin set). A UDP program (``Program.udp``) reads a
:class:`MemUdp` instead, the service's own listening-UDP link (``AutopilotUdp``) over in-memory datagrams: each op
is one datagram from one of many senders (the autopilot's port, a few other local ports, a fresh port every time).

Properties checked by :func:`run_program`:
1. no exception escapes the service (parsing, dispatch, ingest, filter, outputs, periodic tasks, logging);
2. every frame the parser delivers is counted (``mavlink.bad_crc`` or ``mavlink.bad_data`` for BAD_DATA, else
   ``rx.<TYPE>``), every IMU message of the configured type is accounted for (``imu.malformed`` + ``imu.absurd`` +
   ``imu.bad_time`` + the navigator's ``imu.received``), every non-finite IMU sample is counted ``imu.malformed``,
   every absurd one ``imu.absurd`` and every one stamped beyond 2^53 µs ``imu.bad_time``, every GPS_RAW_INT is
   accounted for (``gps.no_3d_fix`` + ``gps.no_time_reference`` + the navigator's ``gps.received``) and every fix
   beyond the poles is counted ``gps.malformed``; counter names stay a bounded set;
3. the filter state stays finite: ``nav.filter`` is None or ``healthy()``, and ``estimate()`` is finite;
4. UDP programs: every datagram the service sent went to an address that had sent a frame of the autopilot it
   follows (its system, component 1), at most one address per move of the link, and no parameter write or reset
   took effect that did not come from the followed autopilot's address.
5. the filter is never ahead of the IMU stream's latest time by more than one gap (``max_imu_gap_s``): an
   isolated sample stamped off the stream's clock (time token "off": repeated, late, or at least 0.9 s off) is
   never integrated on its own; only a chain of samples each within a gap of the one before can take it there.
"""

from __future__ import annotations

import errno
import functools
import io
import math
import pickle
import time
from collections import Counter, deque
from dataclasses import dataclass, field

from companion.adapters.mavlink_ingest import (
    DEGE7_TO_RAD,
    EPOCH_LIKE_US,
    MAX_ACCEL_MPS2,
    MAX_GYRO_RPS,
    MAX_IMU_TIME_S,
    MG_TO_MPS2,
)
from companion.adapters.mavlink_io import AutopilotUdp, mavlink, mavutil
from companion.onboard.config import load_config
from companion.onboard.gcs import RESET_COMMAND, GroundStation
from companion.onboard.params import PARAMS, ParamStore
from companion.onboard.service import CompanionService

from .common import (
    ADVERSARIAL_FLOAT32,
    INT_RANGES,
    Reader,
    adversarial_ints,
    all_finite,
    scratch_dir,
    trim_observability,
)

M = mavlink
IMU_MESSAGES = ("RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU")
MS_TIME = ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")
MSG_CLASSES = {c.msgname: c for c in M.mavlink_map.values()}
KNOWN_NAMES = frozenset(MSG_CLASSES)
WARM_S = 6.0
MAX_OPS = 48

# IMU timestamp steps [µs] from the previous IMU message: mostly 100 Hz, then repeats, small and large steps
# back (out of order, reboot), gaps, and absolute values at the ends of the field's range. "step" and "abs" move
# the stream's clock (what follows continues from there: a consistent jump); "off" stamps one isolated sample
# off the clock and leaves it where it was (ahead, back, repeated: an outlier the following samples contradict).
IMU_TIME_TOKENS: tuple[tuple[str, int], ...] = (
    *(("step", 10_000),) * 8, ("step", 2_500), ("step", 1), ("step", 0), ("step", -1), ("step", -5_000),
    ("step", -999_999), ("step", -1_000_001), ("step", -30_000_000), ("step", 499_999), ("step", 600_000),
    ("step", 59_999_999), ("step", 60_000_001), ("step", 10**9), ("step", 10**15), ("abs", 0), ("abs", 1),
    ("abs", 2**32 - 1), ("abs", 2**53), ("abs", EPOCH_LIKE_US), ("abs", 2**63), ("abs", 2**64 - 1),
    ("off", 900_000), ("off", 30_000_000), ("off", 10**12), ("off", -1_500_000), ("off", -30_000_000),
    ("off", 0), ("off", -10_000),
)  # fmt: skip
# The ingest's "absurd" limits less a little, every axis at once (the spike class): mG and mrad/s, or SI.
SPIKE_ACCEL_MPS2, SPIKE_GYRO_RPS = 15.9 * 9.80665, 29.9
# GPS timestamps: on the IMU clock (now, late, early), UNIX-like (ArduPilot), and the extremes.
GPS_TIME_TOKENS: tuple[tuple[str, int], ...] = (
    *(("imu", 0),) * 4, ("imu", -200_000), ("imu", -600_000), ("imu", 300_000), ("imu", -10**9),
    ("abs", 1_700_000_000_000_000), ("abs", EPOCH_LIKE_US), ("abs", EPOCH_LIKE_US - 1), ("abs", 0),
    ("abs", 2**64 - 1),
)  # fmt: skip
MANGLES = (*("none",) * 12, "flip", "truncate", "duplicate", "garbage_before", "mavlink1", "signed", "split")
OP_KINDS = (
    *("imu",) * 10, *("gps",) * 3, "heartbeat", "heartbeat", "timesync", "origin", "param_set", "param_set",
    "param_request_read", "param_request_list", "command_long", "command_long", "command_int", "ftp",
    "setup_signing", "other_imu", "any", "any", "raw", "frame_garbage",
)  # fmt: skip
KIND_MESSAGE = {
    "gps": "GPS_RAW_INT", "heartbeat": "HEARTBEAT", "timesync": "TIMESYNC", "origin": "GPS_GLOBAL_ORIGIN",
    "param_set": "PARAM_SET", "param_request_read": "PARAM_REQUEST_READ", "param_request_list": "PARAM_REQUEST_LIST",
    "command_long": "COMMAND_LONG", "command_int": "COMMAND_INT", "ftp": "FILE_TRANSFER_PROTOCOL",
    "setup_signing": "SETUP_SIGNING",
}  # fmt: skip
SOURCES = (*((1, 1),) * 6, (1, 0), (1, 197), (2, 1), (255, 190), (0, 0))
PARAM_NAMES = tuple(p.name.encode() for p in PARAMS)
COMMANDS = (RESET_COMMAND, RESET_COMMAND, M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 65535)

# UDP programs: who sends each datagram. 0 the autopilot (the address a warm template follows), 1–3 other local
# ports, 4 a port never seen before (a flood of senders).
UDP_SENDERS = (*(0,) * 8, 1, 2, 3, 4, 4, 4)
AUTOPILOT_ADDR = ("127.0.0.1", 40000)
UDP_OP_S = 0.05  # host time per op on a UDP link's clock: 4 ops of silence let the link move

BASE = object()  # a field left at the template's plausible value


@dataclass
class Op:
    """One item of the byte stream: ``kind`` (see OP_KINDS), the message name, field overrides (name → value,
    arrays as lists), the (system, component) it comes from, its time token and how its frame is damaged."""

    kind: str
    msg: str = ""
    fields: dict = field(default_factory=dict)
    src: tuple[int, int] = (1, 1)
    time: tuple[str, int] = ("step", 10_000)
    mangle: str = "none"
    data: bytes = b""  # raw bytes, a random payload, or the randomness a mangle uses
    addr: int = 0  # UDP programs: the sender (UDP_SENDERS)


@dataclass
class Program:
    imu_message: str = "RAW_IMU"
    warm: bool = True
    ops: list[Op] = field(default_factory=list)
    udp: bool = False  # read through MemUdp, one datagram per op


# -- the link and the templates --------------------------------------------------------------------------------
class MemLink(mavutil.mavfile):
    """A pymavlink link over an in-memory byte stream (read like a serial port); what is written is counted."""

    def __init__(self) -> None:
        super().__init__(None, "fuzz", source_system=1, source_component=197)
        self.inbox = bytearray()
        self.bytes_out = 0

    def recv(self, n=None) -> bytes:
        n = n or 1
        b = bytes(self.inbox[:n])
        del self.inbox[:n]
        return b

    def write(self, buf) -> None:
        self.bytes_out += len(buf)

    def close(self) -> None:
        pass


class _MemSocket:
    """A UDP socket's two calls over memory: datagrams in (with their source), destinations out."""

    def __init__(self) -> None:
        self.inbox: deque[tuple[bytes, tuple[str, int]]] = deque()
        self.sent_to: list[tuple[str, int]] = []

    def recvfrom(self, n: int) -> tuple[bytes, tuple[str, int]]:
        if not self.inbox:
            raise BlockingIOError(errno.EAGAIN, "no datagram")
        return self.inbox.popleft()

    def sendto(self, buf, addr: tuple[str, int]) -> int:
        self.sent_to.append(addr)
        return len(buf)

    def close(self) -> None:
        pass


class MemUdp(AutopilotUdp):
    """The service's listening UDP link (:class:`AutopilotUdp`) over a :class:`_MemSocket`, on a clock the program
    advances (``now``)."""

    def __init__(self) -> None:
        mavutil.mavfile.__init__(self, None, "fuzz-udp", source_system=1, source_component=197)
        self.port = _MemSocket()
        self.init_peer()
        self.now = 0.0
        self.clock = lambda: self.now
        self.fresh_port = 50000

    def sender(self, which: int) -> tuple[str, int]:
        if which == 0:
            return AUTOPILOT_ADDR
        if which < 4:
            return ("127.0.0.1", 40000 + which)
        self.fresh_port += 1
        return ("127.0.0.1", self.fresh_port)

    def close(self) -> None:
        pass


def _state_dir() -> str:
    """Where the ground station persists PARAM_SETs (params.json)."""
    return scratch_dir("companion-fuzz-")


def _imu_frame(enc, kind: str, t_us: int, acc_mps2, gyr_rps) -> bytes:
    if kind == "HIGHRES_IMU":
        return enc.highres_imu_encode(t_us, *acc_mps2, *gyr_rps, 0, 0, 0, 0, 0, 0, 0, 0b111111).pack(enc)
    ia = [max(-32768, min(32767, round(a / MG_TO_MPS2))) for a in acc_mps2]
    ig = [max(-32768, min(32767, round(g * 1e3))) for g in gyr_rps]
    if kind == "RAW_IMU":
        return enc.raw_imu_encode(t_us, *ia, *ig, 0, 0, 0, 0).pack(enc)
    encode = getattr(enc, kind.lower() + "_encode")
    return encode(t_us // 1000, *ia, *ig, 0, 0, 0).pack(enc)


class _Pickler(pickle.Pickler):
    """Pickles a service with its link and the ground station's encoder left out (pymavlink objects hold
    ``struct.Struct``, which neither pickles nor deep-copies)."""

    def __init__(self, file, external: dict[int, str]) -> None:
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.external = external

    def persistent_id(self, obj):
        return self.external.get(id(obj))


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, objects: dict[str, object]) -> None:
        super().__init__(file)
        self.objects = objects

    def persistent_load(self, pid):
        return self.objects[pid]


def snapshot(svc: CompanionService) -> bytes:
    """The service as bytes, to be restored any number of times by :func:`restore`. Unpickling costs half what
    ``copy.deepcopy`` does."""
    buf = io.BytesIO()
    _Pickler(buf, {id(svc.conn): "conn", id(svc.ground.forward.mav): "gcs_mav"}).dump(svc)
    return buf.getvalue()


def restore(blob: bytes, src_system: int, udp: bool = False) -> CompanionService:
    """An independent service from :func:`snapshot` on a fresh :class:`MemLink` (``udp``: :class:`MemUdp`); the
    ground station's encoder is a fresh one too (it is only used with a ground-station endpoint, and there is
    none)."""
    conn = MemUdp() if udp else MemLink()
    conn.mav.robust_parsing = True
    conn.mav.srcSystem = src_system
    gcs_mav = M.MAVLink(None, srcSystem=1, srcComponent=197)
    svc = _Unpickler(io.BytesIO(blob), {"conn": conn, "gcs_mav": gcs_mav}).load()
    svc.ground.bind(svc)
    if udp and svc.target_system is not None:  # the warm-up's autopilot, heard from its address just now
        conn.peer, conn.peer_heard, conn.peer_system = AUTOPILOT_ADDR, conn.now, svc.target_system
    return svc


@dataclass
class Template:
    svc: CompanionService
    last_imu_us: int
    lat_rad: float
    lon_rad: float
    alt_m: float
    vel_n_mps: tuple[float, float]
    blob: bytes = b""

    def __post_init__(self) -> None:
        self.blob = snapshot(self.svc)

    def fork(self, udp: bool = False) -> CompanionService:
        """An independent copy of the template's service on a fresh link."""
        return restore(self.blob, self.svc.conn.mav.srcSystem, udp)


_TEMPLATES: dict[tuple[str, bool], Template] = {}


def new_service(imu_message: str) -> CompanionService:
    cfg = load_config(None)
    cfg.imu.message = imu_message
    cfg.zenoh.enabled = False
    cfg.recording.enabled = False
    cfg.state_directory = _state_dir()
    conn = MemLink()
    conn.mav.robust_parsing = True
    svc = CompanionService(cfg, conn)
    ground = GroundStation(cfg, ParamStore(cfg, {}))
    svc.ground = ground
    ground.bind(svc)
    return svc


def template(imu_message: str, warm: bool) -> Template:
    """The service a program starts from; warm: 6 s of the paper flight in ``imu_message`` frames behind it."""
    key = (imu_message, warm)
    t = _TEMPLATES.get(key)
    if t is not None:
        return t
    from sitl.scenarios import make_scenario, simulate

    svc = new_service(imu_message)
    sim = simulate(make_scenario("paper", duration_s=WARM_S + 1.0), 0, camera=False, t_end_s=WARM_S)
    fix0 = sim.gps[0][1]
    lat, lon, alt, vel = fix0.lat_rad, fix0.lon_rad, fix0.alt_m, fix0.vel_n_mps
    last_us = 0
    if warm:
        from sitl.mavlink_io import gps_raw_int

        enc = M.MAVLink(None, srcSystem=1, srcComponent=1)
        conn = svc.conn
        hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
        conn.inbox += hb.pack(enc)
        for _, kind, x in sim.events():
            if kind == sim.IMU:
                last_us = round(x.time_s * 1e6)
                acc = (x.dvel_b_mps / x.dt_s).tolist()
                gyr = (x.dtheta_b_rad / x.dt_s).tolist()
                conn.inbox += _imu_frame(enc, imu_message, last_us, acc, gyr)
            else:
                conn.inbox += gps_raw_int(enc, round(x.time_s * 1e6), x).pack(enc)
            while conn.inbox:
                svc.link.read_available()
        if imu_message in MS_TIME:
            last_us = last_us // 1000 * 1000
        assert svc.nav.initialized and svc.origin is not None and svc.target_system == 1, "warm-up failed"
        est = svc.nav.estimate()
        lat, lon, alt, vel = est.lat_rad, est.lon_rad, est.alt_m, est.vel_n_mps
        trim_observability(svc)
    t = _TEMPLATES[key] = Template(svc, last_us, lat, lon, alt, (float(vel[0]), float(vel[1])))
    return t


# -- programs → bytes ------------------------------------------------------------------------------------------
@functools.cache
def field_specs(name: str) -> tuple[tuple[str, str, int], ...]:
    """(field, C type, array length or 0) in constructor order."""
    cls = MSG_CLASSES[name]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    return tuple((f, t, lengths[f]) for f, t in zip(cls.fieldnames, cls.fieldtypes, strict=True))


def _baseline(name: str, tpl: Template, clock_us: int) -> dict:
    """Plausible values: level flight at the template's position, moving on with its velocity."""
    dt = max(0.0, (clock_us - tpl.last_imu_us) * 1e-6)
    dt = dt if dt < 120.0 else 0.0  # after a jump of the clock (a reset): back at the template's position
    vn, ve = tpl.vel_n_mps
    lat = tpl.lat_rad + vn * dt / 6_378_137.0
    lon = tpl.lon_rad + ve * dt / (6_378_137.0 * max(0.1, math.cos(tpl.lat_rad)))
    if name in ("RAW_IMU", *MS_TIME):
        return {"zacc": -1000, "id": 0}
    if name == "HIGHRES_IMU":
        return {"zacc": -9.80665, "fields_updated": 0b111111, "id": 0}
    if name == "GPS_RAW_INT":
        speed = math.hypot(vn, ve)
        return {
            "fix_type": 3, "lat": round(math.degrees(lat) * 1e7), "lon": round(math.degrees(lon) * 1e7),
            "alt": round(tpl.alt_m * 1e3), "eph": 120, "epv": 200, "vel": round(speed * 100),
            "cog": round(math.degrees(math.atan2(ve, vn)) * 100) % 36000, "satellites_visible": 12,
            "alt_ellipsoid": round(tpl.alt_m * 1e3), "h_acc": 1500, "v_acc": 3000, "vel_acc": 200,
        }  # fmt: skip
    if name == "HEARTBEAT":
        return {"type": M.MAV_TYPE_FIXED_WING, "autopilot": M.MAV_AUTOPILOT_ARDUPILOTMEGA, "system_status": 4,
                "mavlink_version": 3}  # fmt: skip
    if name == "TIMESYNC":
        return {"tc1": 0, "ts1": 123_456_789, "target_system": 0, "target_component": 0}
    if name == "GPS_GLOBAL_ORIGIN":
        return {"latitude": round(math.degrees(tpl.lat_rad) * 1e7), "longitude": round(math.degrees(tpl.lon_rad) * 1e7),
                "altitude": round(tpl.alt_m * 1e3)}  # fmt: skip
    common = {"target_system": 1, "target_component": 197}
    if name == "PARAM_SET":
        return {**common, "param_id": PARAM_NAMES[0], "param_value": 1e-3, "param_type": 9}
    if name == "PARAM_REQUEST_READ":
        return {**common, "param_id": PARAM_NAMES[0], "param_index": -1}
    if name in ("COMMAND_LONG", "COMMAND_INT"):
        return {**common, "command": RESET_COMMAND, "param1": 1.0}
    return common if any(f == "target_component" for f, _, _ in field_specs(name)) else {}


def _zero(ctype: str, length: int):
    if ctype == "char":
        return b""
    v = 0.0 if ctype in ("float", "double") else 0
    return [v] * length if length else v


def _clamp(v: int, ctype: str) -> int:
    lo, hi = INT_RANGES[ctype]
    return max(lo, min(hi, v))


def _message(op: Op, tpl: Template, clock_us: int, msg_name: str):
    """The MAVLink message object of ``op`` (every value packable: in range for its C type)."""
    base = _baseline(msg_name, tpl, clock_us)
    values = []
    for f, ctype, length in field_specs(msg_name):
        v = op.fields.get(f, BASE)
        if v is BASE:
            v = base.get(f, BASE)
            if isinstance(v, int) and ctype in INT_RANGES:
                v = _clamp(v, ctype)  # the moving baseline position leaves int32 after a large time jump
        if v is BASE:
            v = _zero(ctype, length)
        values.append(v)
    return MSG_CLASSES[msg_name](*values)


@functools.cache
def _time_field(msg_name: str) -> tuple[str, str] | None:
    for f, ctype, _ in field_specs(msg_name):
        if f in ("time_usec", "time_boot_ms"):
            return f, ctype
    return None


def _frame(enc, op: Op, tpl: Template, clock_us: int, msg_name: str, t_value: int | None) -> bytes:
    m = _message(op, tpl, clock_us, msg_name)
    tf = _time_field(msg_name)
    if tf is not None and t_value is not None:
        setattr(m, tf[0], _clamp(t_value, tf[1]))
    enc.srcSystem, enc.srcComponent = op.src
    if op.mangle == "mavlink1" and m.id < 256:
        return m.pack(enc, force_mavlink1=True)
    b = m.pack(enc)
    if op.mangle == "signed":  # the signed flag and a (wrong) signature block: we have no key, so it passes
        b = bytes([b[0], b[1], b[2] | 0x01, *b[3:]]) + (op.data + bytes(13))[:13]
    return b


def spike_fields(imu_message: str, sign: int = 1) -> dict:
    """Field overrides of one in-range spike: every accelerometer and gyro axis just inside the absurd limits."""
    acc, gyr = sign * SPIKE_ACCEL_MPS2, sign * SPIKE_GYRO_RPS
    if imu_message != "HIGHRES_IMU":
        acc, gyr = round(acc / MG_TO_MPS2), round(gyr * 1e3)
    return {f"{a}acc": acc for a in "xyz"} | {f"{a}gyro": gyr for a in "xyz"}


def _any_frame(op: Op) -> bytes:
    """A MAVLink 2 frame of message id ``fields['msgid']`` with ``data`` as payload and a valid CRC."""
    msgid = op.fields.get("msgid", 0) & 0xFFFFFF
    payload = op.data[:255]
    sysid, compid = op.src
    hdr = bytes([0xFD, len(payload), 0, 0, op.fields.get("seq", 0) & 0xFF, sysid, compid,
                 msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])  # fmt: skip
    crc = M.x25crc(hdr[1:] + payload)
    cls = M.mavlink_map.get(msgid)
    crc.accumulate(bytes([cls.crc_extra if cls is not None else op.fields.get("crc_extra", 0) & 0xFF]))
    return hdr + payload + crc.crc.to_bytes(2, "little")


def _damage(b: bytes, op: Op) -> bytes:
    r = Reader(op.data)
    if op.mangle == "flip" and b:
        i = r.below(len(b))
        return b[:i] + bytes([b[i] ^ (r.u8() or 0x01)]) + b[i + 1 :]
    if op.mangle == "truncate" and b:
        return b[: r.below(len(b))]
    if op.mangle == "duplicate":
        return b + b
    if op.mangle == "garbage_before":
        return op.data[:32] + b
    return b


# -- running a program -----------------------------------------------------------------------------------------
@dataclass
class Outcome:
    """What the run saw: parsed frames by type, IMU/GPS classification by the oracle, the service's counters."""

    frames: Counter
    imu_routed: int = 0
    imu_nonfinite: int = 0
    imu_absurd: int = 0
    imu_bad_time: int = 0
    gps_routed: int = 0
    gps_to_nav: int = 0
    gps_beyond_pole: int = 0
    stream_max_us: int = 0  # the latest IMU time of the stream (of what is not an isolated "off" sample)
    max_lead_s: float = 0.0  # how far the filter was ever ahead of it
    held_before: int = 0  # IMU samples the template's guard held
    before: tuple[Counter, Counter] = (Counter(), Counter())  # the service's and navigator's counters at the start
    svc: CompanionService | None = None
    ap_addrs: set = field(default_factory=set)  # UDP: senders of the followed autopilot's frames


def _imu_oracle(msg, kind: str) -> str:
    """The adapter's classification restated from the wire values: ok, malformed (non-finite) or absurd."""
    if kind == "HIGHRES_IMU":
        acc = (msg.xacc, msg.yacc, msg.zacc)
        gyr = (msg.xgyro, msg.ygyro, msg.zgyro)
    else:
        acc = tuple(v * MG_TO_MPS2 for v in (msg.xacc, msg.yacc, msg.zacc))
        gyr = tuple(v * 1e-3 for v in (msg.xgyro, msg.ygyro, msg.zgyro))
    if not all(math.isfinite(v) for v in (*acc, *gyr)):
        return "malformed"
    if max(map(abs, acc)) > MAX_ACCEL_MPS2 or max(map(abs, gyr)) > MAX_GYRO_RPS:
        return "absurd"
    t = msg.time_boot_ms * 1e-3 if kind in MS_TIME else msg.time_usec * 1e-6
    return "bad_time" if t > MAX_IMU_TIME_S else "ok"


def run_program(prog: Program, check: bool = True) -> Outcome:
    """Feed ``prog`` to a fresh copy of its template and check the properties (module docstring)."""
    tpl = template(prog.imu_message, prog.warm)
    svc = tpl.fork(prog.udp)
    conn = svc.conn
    out = Outcome(Counter(), svc=svc)
    kind = prog.imu_message
    before_svc, before_nav = Counter(svc.counters), Counter(svc.nav.counters)
    out.before = (before_svc, before_nav)

    def spy(msg, _handle=svc.handle):
        mtype = msg.get_type()
        out.frames[mtype] += 1
        routed = svc.target_system is None or msg.get_srcSystem() == svc.target_system
        if routed and mtype == kind and svc.ingest.accepts(msg):
            out.imu_routed += 1
            verdict = _imu_oracle(msg, kind)
            out.imu_nonfinite += verdict == "malformed"
            out.imu_absurd += verdict == "absurd"
            out.imu_bad_time += verdict == "bad_time"
        elif routed and mtype == "GPS_RAW_INT":
            out.gps_routed += 1
            if msg.fix_type >= 3 and (msg.time_usec < EPOCH_LIKE_US or svc.nav.filter is not None):
                out.gps_to_nav += 1
                out.gps_beyond_pole += abs(msg.lat * DEGE7_TO_RAD) > math.pi / 2
        if not prog.udp:
            _handle(msg)
            return
        writes = svc.counters["params.set"] + svc.counters["command.reset"]
        _handle(msg)
        if svc.counters["params.set"] + svc.counters["command.reset"] != writes:
            assert conn.rx_addr == conn.peer, f"a {mtype} from {conn.rx_addr} took effect (autopilot {conn.peer})"
        if msg.get_srcSystem() == svc.target_system and msg.get_srcComponent() == 1:
            out.ap_addrs.add(conn.rx_addr)

    svc.handle = spy
    if prog.udp and conn.peer is not None:
        out.ap_addrs.add(conn.peer)
    enc = M.MAVLink(None, srcSystem=1, srcComponent=1)
    clock_us = out.stream_max_us = tpl.last_imu_us
    out.held_before = svc.nav.imu_guard.held
    for op in prog.ops[:MAX_OPS]:
        addr = conn.sender(op.addr) if prog.udp else None
        if op.kind == "raw":
            b = op.data
        elif op.kind == "frame_garbage":
            b = b"\xfd" + op.data
        elif op.kind == "any":
            b = _damage(_any_frame(op), op)
        else:
            name = op.msg or (kind if op.kind == "imu" else KIND_MESSAGE[op.kind])
            t_value = None
            if op.kind in ("imu", "other_imu"):
                how, v = op.time
                t_value = v if how == "abs" else clock_us + v
                t_value = max(0, min(2**64 - 1, t_value))
                if name in MS_TIME:
                    t_value //= 1000
                t_us = min(t_value * 1000, 2**64 - 1) if name in MS_TIME else t_value
                if op.kind == "imu" and how != "off":
                    clock_us = t_us
                if name == kind and how != "off":
                    out.stream_max_us = max(out.stream_max_us, t_us)
            elif op.kind == "gps":
                how, v = op.time
                t_value = v if how == "abs" else clock_us + v
            b = _frame(enc, op, tpl, clock_us, name, t_value)
            if op.mangle == "split":  # two halves, drained in between: a frame across two reads
                cut = len(b) // 2
                _feed(conn, b[:cut], addr)
                _drain(svc)
                b = b[cut:]
            b = _damage(b, op)
        _feed(conn, b, addr)
        _drain(svc)
        if svc.nav.filter is not None:
            out.max_lead_s = max(out.max_lead_s, svc.nav.filter.time_s - out.stream_max_us * 1e-6)
    _periodic(svc)
    if check:
        check_outcome(out, before_svc, before_nav)
    return out


def _feed(conn, b: bytes, addr) -> None:
    if addr is None:
        conn.inbox += b
    else:
        conn.now += UDP_OP_S
        if b:
            conn.port.inbox.append((b, addr))


def _drain(svc: CompanionService) -> None:
    conn = svc.conn
    inbox = conn.port.inbox if isinstance(conn, MemUdp) else conn.inbox
    for _ in range(10_000):
        svc.link.read_available()  # returns when the link has nothing more, after 1000 messages, or after line noise
        if not inbox:
            svc.link.read_available()  # parse_char may still hold a complete frame in its own buffer
            return
    raise AssertionError("the service did not drain its link")


def _periodic(svc: CompanionService) -> None:
    """What the service's loop does between reads; none of it may raise on whatever state the input left."""
    now = time.monotonic()
    svc.heartbeat()
    svc.request_streams()
    svc.health()
    svc.summary()
    svc.systemd_state(now)
    svc.clock_offset_ns()
    svc.ground.tick(now)
    watch = getattr(svc, "fault_watch", None)  # flags from the loop (being added alongside this work)
    if watch is not None:
        watch.tick(now)


def check_outcome(out: Outcome, before_svc: Counter, before_nav: Counter) -> None:
    svc = out.svc
    c = svc.counters - before_svc
    n = svc.nav.counters - before_nav
    # 1. every frame delivered by the parser is counted once
    unknown = 0
    for mtype, k in out.frames.items():
        if mtype.startswith("UNKNOWN_"):
            unknown += k
            continue
        if mtype == "BAD_DATA":  # split by pymavlink's reason: a failed CRC, or bytes that are not a frame
            bad = c["mavlink.bad_crc"] + c["mavlink.bad_data"]
            assert bad == k, f"{k} BAD_DATA frames parsed, mavlink.bad_crc + mavlink.bad_data say {bad}"
            continue
        key = f"rx.{mtype}"
        assert c[key] == k, f"{k} {mtype} frames parsed, counter {key} says {c[key]}"
    assert c["rx.unknown"] == unknown, (c["rx.unknown"], unknown)
    names = {k[3:] for k in svc.counters if k.startswith("rx.")} - {"other_system", "other_autopilot"}
    assert names <= KNOWN_NAMES | {"unknown"}, f"unbounded counter names: {sorted(names - KNOWN_NAMES)[:5]}"
    # 2. IMU and GPS accounting
    assert c["imu.malformed"] == out.imu_nonfinite, (c["imu.malformed"], out.imu_nonfinite)
    assert c["imu.absurd"] == out.imu_absurd, (c["imu.absurd"], out.imu_absurd)
    assert c["imu.bad_time"] == out.imu_bad_time, (c["imu.bad_time"], out.imu_bad_time)
    dropped = c["imu.malformed"] + c["imu.absurd"] + c["imu.bad_time"]
    assert out.imu_routed == dropped + n["imu.received"], (out.imu_routed, c, n)
    rejected = ("imu.malformed", "imu.duplicate", "imu.out_of_order", "imu.time_outlier", "imu.spike")
    assert n["imu.received"] >= sum(n[k] for k in rejected) + svc.nav.imu_guard.held - out.held_before
    # An isolated sample off the stream's clock is never integrated alone. Three samples each within a gap of the one
    # before are a stream, though, whichever of them the program meant as "off": hence the gap's allowance.
    gap = svc.nav.cfg.max_imu_gap_s
    assert out.max_lead_s <= gap + 1e-6, f"filter {out.max_lead_s:.6f} s ahead of the IMU stream"
    assert out.gps_routed == c["gps.no_3d_fix"] + c["gps.no_time_reference"] + n["gps.received"], (out, c, n)
    assert n["gps.received"] == out.gps_to_nav, (n["gps.received"], out.gps_to_nav)
    assert n["gps.malformed"] >= out.gps_beyond_pole
    # 3. the filter stays finite
    check_finite(svc.nav)
    # 4. on UDP, frames only to the followed autopilot's address
    conn = svc.conn
    if isinstance(conn, MemUdp):
        dests = set(conn.port.sent_to)
        assert dests <= out.ap_addrs, f"sent to {sorted(dests - out.ap_addrs)}, not the autopilot's address"
        assert len(dests) <= 1 + conn.peer_moves, (dests, conn.peer_moves)


def check_finite(nav) -> None:
    f = nav.filter
    if f is None:
        assert nav.estimate() is None
        return
    assert f.healthy(), "filter unhealthy after the input (the navigator must have reset it)"
    est = nav.estimate()
    assert est is not None
    assert all_finite(
        est.time_s, est.lat_rad, est.lon_rad, est.alt_m, est.vel_n_mps, est.C_b_n, est.euler_rad, est.omega_b_rps,
        est.sd_pos_n_m, est.sd_vel_n_mps, est.sd_euler_rad, est.bias_gyro_rps, est.bias_accel_mps2,
    ), f"estimate not finite: {est}"  # fmt: skip
    att = nav.attitude()
    assert att is not None and all_finite(att[0], att[1])


# -- bytes → program (atheris, the random runner) --------------------------------------------------------------
def _value(r: Reader, ctype: str, length: int):
    if length and ctype != "char":
        return [_value(r, ctype, 0) for _ in range(length)]
    if ctype == "char":
        return r.choice(PARAM_NAMES) if r.chance(1, 2) else r.blob(length)[: length or 1]
    if ctype in ("float", "double"):
        return r.choice(ADVERSARIAL_FLOAT32) if r.chance(3, 4) else r.float32()
    lo, hi = INT_RANGES[ctype]
    return r.choice(adversarial_ints(lo, hi)) if r.chance(1, 2) else r.int_in(lo, hi)


def _fields(r: Reader, name: str, rate: int) -> dict:
    """Field overrides: each field with probability rate/256."""
    out = {}
    for f, ctype, length in field_specs(name):
        if r.chance(rate):
            out[f] = _value(r, ctype, length)
    return out


def op_from_reader(r: Reader, imu_message: str) -> Op:
    kind = r.choice(OP_KINDS)
    if kind == "raw":
        return Op(kind, data=r.blob(64))
    if kind == "frame_garbage":
        return Op(kind, data=r.blob(48))
    src = r.choice(SOURCES)
    mangle = r.choice(MANGLES)
    if kind == "any":
        cls_ids = sorted(M.mavlink_map)
        msgid = r.choice(cls_ids) if r.chance(3, 4) else r.int_in(0, 2**24 - 1)
        return Op(kind, fields={"msgid": msgid, "seq": r.u8(), "crc_extra": r.u8()}, src=src, mangle=mangle,
                  data=r.blob(80))  # fmt: skip
    if kind == "imu":
        name = imu_message
    elif kind == "other_imu":
        name = r.choice(IMU_MESSAGES)
    else:
        name = KIND_MESSAGE[kind]
    fields = _fields(r, name, 40 if kind in ("imu", "gps") else 64)
    if kind == "imu" and r.chance(1, 8):
        fields |= spike_fields(name, 1 if r.chance(1, 2) else -1)
    if kind in ("imu", "other_imu"):
        t = r.choice(IMU_TIME_TOKENS)
    elif kind == "gps":
        t = r.choice(GPS_TIME_TOKENS)
    else:
        t = ("step", 0)
    if kind in ("param_set", "param_request_read") and "param_id" not in fields:
        fields["param_id"] = r.choice(PARAM_NAMES)
    if kind in ("command_long", "command_int") and "command" not in fields:
        fields["command"] = r.choice(COMMANDS)
    data = r.take(16) if mangle != "none" else b""
    return Op(kind, name, fields, src, t, mangle, data)


def program_from_bytes(data: bytes) -> Program:
    r = Reader(data)
    head = r.u8()
    prog = Program(IMU_MESSAGES[head % 8] if head % 8 < 5 else "RAW_IMU", warm=not head & 0x80, udp=bool(head & 0x40))
    while not r.exhausted and len(prog.ops) < MAX_OPS:
        op = op_from_reader(r, prog.imu_message)
        if prog.udp:
            op.addr = r.choice(UDP_SENDERS)
        prog.ops.append(op)
    return prog


def fuzz_one(data: bytes) -> None:
    run_program(program_from_bytes(data))

