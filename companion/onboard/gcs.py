"""The companion's MAVLink front to the ground: a ground-station endpoint, the parameter protocol, commands,
diagnostics and signing. The service calls it from a few thin hooks (``CompanionService.ground``).

Routing, as mavlink-router does it:
- every frame from the autopilot goes to the ground station as received (system, component, sequence and any
  signature kept), except those addressed to us alone (``target_component`` 197: the answers to our own
  commands); our own messages go there too, at the ground-station rates of ``[gcs]`` (ATTITUDE, the estimate,
  HEARTBEAT), with their own sequence, and not our commands to the autopilot;
- the ground-station link has a byte budget (``gcs.max_bytes_per_s``: at most that many bytes in any one second).
  Forwarded frames may fill at most ``FORWARD_SHARE`` of it, so that our messages and the ones a ground station
  cannot do without (``PRIORITY``: HEARTBEAT, STATUSTEXT, PARAM_VALUE, COMMAND_ACK, ours or forwarded) find room
  under a flood. What does not fit is dropped and counted, never queued;
- every frame from the ground station goes to the autopilot as received, unless it is addressed to our component
  alone (``target_system`` ours or 0 and ``target_component`` 197): those we answer and keep. Broadcasts
  (``target_component`` 0) are answered where they concern us (PARAM_REQUEST_LIST, a PARAM_SET of one of our
  names) and forwarded too;
- the same requests reaching us over the autopilot link (a ground station on the autopilot's own radio, routed by
  ArduPilot) are answered the same way. Replies go out like all our messages: to the autopilot and the ground
  station.

Who may change things: a PARAM_SET or a command is carried out only when it is authorized. With signing on (a key
loaded), that is a good signature with our key, whichever link it came over (a ground station behind the
autopilot's radio signs as well: the autopilot forwards its frames unchanged). Without signing, it must come from a
configured ground-station identity (``gcs.ground_station_ids``, system:component) and, over a listening UDP
autopilot link, from the autopilot's own address (any local process can send to that port). Refused ones are
counted (``params.refused_unsigned``, ``params.refused_source``, ``command.refused_*``) and answered as refused
(PARAM_VALUE with the value unchanged, COMMAND_ACK DENIED). Reads (parameter list and values,
AUTOPILOT_VERSION) are open.

Commands addressed to component 197: ``MAV_CMD_USER_1`` (31010) with param1 = 1 resets the navigation filter
(ACCEPTED; any other param1 DENIED); ``MAV_CMD_REQUEST_MESSAGE`` for AUTOPILOT_VERSION (our parameter encoding in
its capabilities); anything else is answered UNSUPPORTED. MAVLink FTP requests are refused with a NAK (we have no
files), so a ground station that tries FTP first for parameters (MAVProxy) falls back at once to PARAM_REQUEST_LIST.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import deque
from collections.abc import Callable
from importlib import metadata

from companion.adapters.gcs_endpoint import Endpoint
from companion.adapters.mavlink_io import mavlink
from companion.adapters.signing import LinkSigning, load_key, message_ids
from companion.nav.types import EventLevel
from companion.onboard.gcs_config import parse_ids
from companion.onboard.params import BY_NAME, PARAMS, ParamDef, ParamStore, decode, encode, load_persisted, normalize

log = logging.getLogger("companion.onboard.gcs")

M = mavlink
HANDLED = frozenset(
    {
        M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
        M.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
        M.MAVLINK_MSG_ID_PARAM_SET,
        M.MAVLINK_MSG_ID_COMMAND_LONG,
        M.MAVLINK_MSG_ID_COMMAND_INT,
        M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,
        M.MAVLINK_MSG_ID_SETUP_SIGNING,
    }
)
RESET_COMMAND = M.MAV_CMD_USER_1
FTP_NAK, FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 129, 7, 10
FTP_OPEN_OPS = (4, 6, 11, 15)  # OpenFileRO, CreateFile, OpenFileWO, BurstReadFile
# What the ground station is given first within the byte budget, whoever sent it.
PRIORITY = frozenset(
    {
        M.MAVLINK_MSG_ID_HEARTBEAT,
        M.MAVLINK_MSG_ID_STATUSTEXT,
        M.MAVLINK_MSG_ID_PARAM_VALUE,
        M.MAVLINK_MSG_ID_COMMAND_ACK,
    }
)
FORWARD_SHARE = 0.75  # of gcs.max_bytes_per_s, at most, for forwarded frames outside PRIORITY
# Ours for the autopilot only: its replies are not forwarded either.
_AUTOPILOT_ONLY = frozenset({M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT})
# Our messages that carry their sample's sensor time (field, seconds per unit): their ground-station rate counts
# on it, as the outputs do (a batch of samples read at once is not one instant); the others count on host time.
_SENSOR_TIME = {
    M.MAVLINK_MSG_ID_ATTITUDE: ("time_boot_ms", 1e-3),
    M.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE: ("usec", 1e-6),
    M.MAVLINK_MSG_ID_VISION_SPEED_ESTIMATE: ("usec", 1e-6),
    M.MAVLINK_MSG_ID_ODOMETRY: ("time_usec", 1e-6),
}

STATUSTEXT_LEN = 50  # bytes of text in one STATUSTEXT
MAX_STATUSTEXT_CHUNKS = 6  # a longer text is cut (the log has it whole): a radio link is not for essays


def statustext_chunks(text: str, severity: int, msg_id: int) -> list:
    """STATUSTEXT messages carrying ``text`` (UTF-8): one with ``id`` 0 when it fits 50 bytes, else MAVLink 2
    chunks that a ground station reassembles: ``id`` = ``msg_id`` (1..65535) on each, ``chunk_seq`` 0, 1, 2...,
    the last one shorter than 50 bytes (an empty one after a text of whole chunks). At most
    ``MAX_STATUSTEXT_CHUNKS``; the text is cut on a character boundary beyond that."""
    raw = text.encode()
    if len(raw) <= STATUSTEXT_LEN:
        return [M.MAVLink_statustext_message(severity, raw, 0, 0)]
    limit = STATUSTEXT_LEN * MAX_STATUSTEXT_CHUNKS - 1  # room for the shorter last chunk
    if len(raw) > limit:
        raw = raw[:limit].decode(errors="ignore").encode()
    n = len(raw) // STATUSTEXT_LEN + 1
    return [
        M.MAVLink_statustext_message(severity, raw[i * STATUSTEXT_LEN : (i + 1) * STATUSTEXT_LEN], msg_id, i)
        for i in range(n)
    ]


def _version() -> int:
    try:
        v = metadata.version("companion")
    except metadata.PackageNotFoundError:
        v = "0.0.0"
    parts = [int(x) if x.isdigit() else 0 for x in [*v.split("."), "0", "0"][:3]]
    return parts[0] << 24 | parts[1] << 16 | parts[2] << 8 | M.FIRMWARE_VERSION_TYPE_DEV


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


class GroundStation:
    """See the module docstring. Built by :func:`make_ground_station`; bound to the service by :meth:`bind`."""

    def __init__(
        self,
        cfg,
        params: ParamStore,
        key: bytes | None = None,
        endpoint: Endpoint | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self.params = params
        self.key = key
        self.endpoint = endpoint
        s = cfg.signing
        allow = message_ids(s.allow_unsigned)
        self._allow = allow
        self.gcs_signing = LinkSigning(key, 1, allow) if key is not None and s.gcs else None
        # Signatures of writes and commands on a link that does not check them itself (its own replay windows)
        self._write_signing = LinkSigning(key, 0) if key is not None else None
        self._ids = parse_ids(cfg.gcs.ground_station_ids)
        self.ap_signing: LinkSigning | None = None
        self.svc = None
        self.counters = None
        self.autopilot_type: int | None = None
        self._mav = M.MAVLink(None, srcSystem=1, srcComponent=cfg.outputs.component_id)  # our frames to the GCS
        self._clock = clock  # host time of the byte budget and of our ground-station rates
        self.budget = ByteBudget(cfg.gcs.max_bytes_per_s, FORWARD_SHARE)
        g = cfg.gcs
        self._own_hz = {
            M.MAVLINK_MSG_ID_ATTITUDE: g.attitude_hz,
            M.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE: g.estimate_hz,
            M.MAVLINK_MSG_ID_VISION_SPEED_ESTIMATE: g.estimate_hz,
            M.MAVLINK_MSG_ID_ODOMETRY: g.estimate_hz,
            M.MAVLINK_MSG_ID_HEARTBEAT: g.heartbeat_hz,
        }
        self._own_next: dict[int, tuple[float, float]] = {}  # message id → (next time due, last time sent)
        self._next_nval = 0.0
        self._vision_announced = False  # "vision fusing" said, "vision lost" not yet
        self._latest: dict[str, tuple[float, float]] = {}  # NAMED_VALUE_FLOAT name → (sensor time, value)
        self._nval_t: float | None = None
        self._last_reset_cmd = -math.inf
        self._warn_next: dict[str, float] = {}

    @classmethod
    def for_replay(cls, cfg, svc) -> GroundStation:
        """The part of a ground station a replay needs: it applies a recording's ``/control/in`` records
        (:meth:`apply_recorded`) to ``svc``; no endpoint, no signing, nothing persisted. Autopilot-link requests
        in the replayed stream are not answered again: what they did is in those records."""
        g = cls(cfg, ParamStore(cfg))
        g.svc, g.counters = svc, svc.counters
        return g

    # -- wiring ----------------------------------------------------------------------------------------
    def bind(self, svc) -> None:
        self.svc = svc
        self.counters = svc.counters
        svc.add_status_listener(self._on_status)  # every aid-source record: none missed between two ticks
        if self.endpoint is not None:
            self.endpoint.counters = svc.counters

    def attach_autopilot(self, conn) -> None:
        """A (re)opened autopilot link: pymavlink signs our messages and checks the autopilot's when asked to."""
        s = self.cfg.signing
        if self.key is None or not s.autopilot:
            return
        allow = self._allow
        conn.setup_signing(self.key, True, allow_unsigned_callback=lambda _mav, mid: mid in allow, link_id=0)
        self.ap_signing = LinkSigning(self.key, 0, allow, state=conn.mav.signing)

    def start(self, loop) -> None:
        if self.endpoint is not None:
            self.endpoint.attach(loop)

    def close(self) -> None:
        if self.endpoint is not None:
            self.endpoint.close()

    def _sysid(self) -> int:
        svc = self.svc
        return svc.target_system if svc is not None and svc.target_system is not None else 1

    @property
    def compid(self) -> int:
        return self.cfg.outputs.component_id

    @property
    def bytewise(self) -> bool:
        enc = self.cfg.gcs.param_encoding
        return enc == "bytewise" or (enc == "auto" and self.autopilot_type == M.MAV_AUTOPILOT_PX4)

    # -- the autopilot side (called for every frame from the autopilot) --------------------------------
    def from_autopilot(self, msg) -> bool:
        """Forward ``msg`` to the ground station; True when it was a request for us alone (handled here)."""
        mid = msg.get_msgId()
        if self.endpoint is not None and self.cfg.gcs.forward_autopilot:
            if self._exclusively_ours(msg):
                self.counters["gcs.fwd_for_us"] += 1  # an answer to our own command, or a request for us alone
            else:
                self._to_gcs(msg.get_msgbuf(), mid, forwarded=True)
        if mid in HANDLED:
            return self._for_us(msg, lambda: self._refusal(msg, None, autopilot_link=True))
        if mid == 0 and msg.get_srcComponent() == 1:  # HEARTBEAT of an autopilot: its flavour sets the encoding
            self.autopilot_type = msg.autopilot
        return False

    # -- our own messages (called for every message the service sends) --------------------------------
    def own(self, msg) -> None:
        """Send one of our messages to the ground station, at its ground-station rate (``[gcs]``), packed here
        with this link's own sequence: a message sent at 50 Hz to the autopilot and 5 Hz here is then not 90 %
        loss to the ground station."""
        if self.endpoint is None:
            return
        c, mid = self.counters, msg.get_msgId()
        if mid in _AUTOPILOT_ONLY:
            c["gcs.own_autopilot_only"] += 1  # our requests to the autopilot are not the ground station's business
            return
        hz = self._own_hz.get(mid)
        if hz is not None:
            field, unit = _SENSOR_TIME.get(mid, (None, 0.0))
            t = getattr(msg, field) * unit if field is not None else self._clock()
            nxt, last = self._own_next.get(mid, (-math.inf, -math.inf))
            if t < last:
                nxt = -math.inf  # the clock went back (an autopilot reboot, a filter reset): start again
            if hz <= 0 or t < nxt - 0.1 / hz:  # a little early is on time: a 1 Hz timer's jitter halves no rate
                c["gcs.own_decimated"] += 1
                return
            base = nxt if nxt > -math.inf else t
            self._own_next[mid] = (max(base + 1.0 / hz, t - 0.5 / hz), t)  # on time on average, not drifting late
        mav = self._mav
        mav.srcSystem = self._sysid()
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self._to_gcs(frame, mid, forwarded=False)

    def _to_gcs(self, frame, mid: int, forwarded: bool) -> None:
        if self.gcs_signing is not None:
            signed = self.gcs_signing.sign(frame)
            if signed is None:
                self.counters["gcs.tx_unsignable"] += 1  # MAVLink 1 or an unknown message: not on a signed link
                return
            frame = signed
        priority = mid in PRIORITY
        if not self.budget.admit(len(frame), forwarded and not priority, self._clock()):
            kind = "priority" if priority else "forwarded" if forwarded else "own"
            self.counters[f"gcs.tx_budget_dropped_{kind}"] += 1
            return
        self.endpoint.send(frame)

    # -- the ground-station side -------------------------------------------------------------------------
    def on_gcs_message(self, msg, source: str) -> bool:
        """One frame from the ground-station endpoint. True when it shows its sender is a ground station of ours
        (signing on: a good signature; off: any MAVLink frame): the endpoint then answers that address."""
        c = self.counters
        if msg.get_type() == "BAD_DATA":
            c["gcs.rx_bad_data"] += 1
            return False
        verdict = None
        if self.gcs_signing is not None:
            verdict = self.gcs_signing.check(msg)
            if verdict in ("unsigned", "bad_signature", "replayed"):
                c[f"gcs.rx_rejected_{verdict}"] += 1
                self._warn_limited(
                    verdict, "rejected a %s %s from the ground station %s", verdict.replace("_", " "), msg.get_type(),
                    source,
                )  # fmt: skip
                return False
            c[f"gcs.rx_{verdict}"] += 1
        c["gcs.rx"] += 1
        mid = msg.get_msgId()
        if mid in HANDLED:
            mine = self._for_us(msg, lambda: self._refusal(msg, verdict, autopilot_link=False))
        else:
            mine = self._exclusively_ours(msg)
        if mine:
            c["gcs.rx_for_us"] += 1
        elif self.cfg.gcs.relay_to_autopilot:
            self._to_autopilot(msg.get_msgbuf())
        return verdict in (None, "signed")

    def _refusal(self, msg, verdict: str | None, autopilot_link: bool) -> str | None:
        """Why a PARAM_SET or command in ``msg`` may not be carried out ("unsigned", "source"), or None (see the
        module docstring). ``verdict``: the ground-station link's own signature check, None where none ran."""
        if self._write_signing is not None:
            if verdict is None:
                if autopilot_link and self.ap_signing is not None and msg.get_signed():
                    return None  # pymavlink checked it (a bad signature comes out as BAD_DATA)
                verdict = self._write_signing.check(msg)
            return None if verdict == "signed" else "unsigned"
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src not in self._ids and (src[0], None) not in self._ids:
            return "source"
        from_peer = getattr(self.svc.conn, "from_peer", None) if autopilot_link else None
        if from_peer is not None and not from_peer():
            return "source"  # a udpin autopilot link: not from the autopilot's address
        return None

    def _refused(self, msg, kind: str, why: str) -> None:
        self.counters[f"{kind}.refused_{why}"] += 1
        reason = "not signed with our key" if why == "unsigned" else "not a ground station of gcs.ground_station_ids"
        src = f"{msg.get_srcSystem()}:{msg.get_srcComponent()}"
        self._warn_limited(f"{kind}.{why}", "refused a %s from %s: %s", msg.get_type(), src, reason)

    def _to_autopilot(self, frame) -> None:
        svc, c = self.svc, self.counters
        if not svc.link_up or svc.conn is None:
            c["gcs.relay_link_down"] += 1
            return
        if self.ap_signing is not None:
            frame = self.ap_signing.sign(frame)
            if frame is None:
                c["gcs.relay_unsignable"] += 1
                return
        try:
            svc.conn.write(bytes(frame))
            c["gcs.relayed"] += 1
        except OSError as e:
            c["gcs.relay_error"] += 1
            log.debug("relay to the autopilot failed: %s", e)

    def _exclusively_ours(self, msg) -> bool:
        ts = getattr(msg, "target_system", None)
        return ts in (0, self._sysid()) and getattr(msg, "target_component", None) == self.compid

    def _for_us(self, msg, refusal) -> bool:
        """Answer a request addressed to us (or to every component); True when it was for us alone. ``refusal()``
        says why a write or command may not be carried out (None: it may); asked only for those."""
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if ts not in (0, self._sysid()) or tc not in (0, self.compid):
            return False
        exclusive = tc == self.compid
        t = msg.get_type()
        if t == "PARAM_REQUEST_LIST":
            self._param_list()
        elif t == "PARAM_REQUEST_READ":
            self._param_read(msg, exclusive)
        elif t == "PARAM_SET":
            self._param_set(msg, exclusive, refusal)
        elif not exclusive:
            pass  # a broadcast command or FTP request is not ours to answer
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, None if msg.command == M.MAV_CMD_REQUEST_MESSAGE else refusal())  # a read: open
        elif t == "FILE_TRANSFER_PROTOCOL":
            self._ftp_nak(msg)
        elif t == "SETUP_SIGNING":
            self.counters["gcs.setup_signing_ignored"] += 1
            self._statustext("SETUP_SIGNING ignored: key comes from a file", M.MAV_SEVERITY_WARNING)
        return exclusive

    # -- parameters --------------------------------------------------------------------------------------
    def _param_value(self, p: ParamDef, index: int):
        v = encode(p, self.params.value(p), self.bytewise)
        return M.MAVLink_param_value_message(p.name.encode(), v, p.type, len(PARAMS), index)

    def _param_list(self) -> None:
        self.counters["params.list"] += 1
        for i, p in enumerate(PARAMS):
            self.svc.send(self._param_value(p, i))

    def _param_read(self, msg, exclusive: bool) -> None:
        i = msg.param_index
        if i != -1:  # by index (the name is then ignored, says the protocol)
            if exclusive and 0 <= i < len(PARAMS):  # an index means something only to the component addressed
                self.counters["params.read"] += 1
                self.svc.send(self._param_value(PARAMS[i], i))
            return
        p = BY_NAME.get(msg.param_id)
        if p is None:
            if exclusive:
                self.counters["params.unknown"] += 1
            return
        self.counters["params.read"] += 1
        self.svc.send(self._param_value(p, PARAMS.index(p)))

    def _param_set(self, msg, exclusive: bool, refusal) -> None:
        p = BY_NAME.get(msg.param_id)
        if p is None:
            if exclusive:
                self.counters["params.unknown"] += 1
            return
        wire = decode(p, msg.param_value, self.bytewise)
        v = normalize(p, wire)
        why = refusal()
        if why is not None:
            self._refused(msg, "params", why)
        elif v is None:
            self.counters["params.rejected"] += 1
            self._statustext(f"{p.name} {wire:g} refused: {p.lo:g}..{p.hi:g}", M.MAV_SEVERITY_WARNING)
        elif self.apply_param(p, v):
            self.counters["params.set"] += 1
            try:
                self.params.save()
            except OSError as e:
                self.counters["params.save_failed"] += 1
                self._statustext(f"params not saved: {e.strerror}", M.MAV_SEVERITY_ERROR)
            if p.live:
                self._statustext(f"{p.name} = {v:g}", M.MAV_SEVERITY_NOTICE)
            else:
                self._statustext(f"{p.name} = {v:g} after a restart", M.MAV_SEVERITY_NOTICE)
        self.svc.send(self._param_value(p, PARAMS.index(p)))  # the answer to a PARAM_SET, accepted or not

    # -- what changes the navigator: recorded here, so that a replay makes the same change at the same point ----
    def apply_param(self, p: ParamDef, v) -> bool:
        """Carry out an accepted parameter value (validated); True when it changed. Recorded first (the
        recording's ``/control/in``): a replay applies it between the same two inputs as the flight did, without
        the decisions (signature, source, retries) that admitted it here."""
        if self.svc.rec is not None:
            self.svc.rec.control_in({"op": "param", "name": p.name, "value": v})
        if not self.params.set(p, v):
            return False
        self._apply(p, v)
        return True

    def apply_reset(self, why: str) -> None:
        """The commanded filter reset (recorded first, as :meth:`apply_param`)."""
        if self.svc.rec is not None:
            self.svc.rec.control_in({"op": "reset", "why": why})
        self.svc.nav.reset(why, EventLevel.NOTICE)
        self.svc.drain_events()

    def apply_recorded(self, event: object) -> bool:
        """Replay one ``/control/in`` record (see :meth:`apply_param`); False (nothing done) when it is not one
        this version knows."""
        if not isinstance(event, dict):
            return False
        if event.get("op") == "reset":
            self.apply_reset(str(event.get("why", "")))
            return True
        if event.get("op") == "reset_counter_base":  # what the flight's process read from its state directory
            value = event.get("value")
            if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 256:
                return False
            self.svc.reset_counter.base = value
            if self.svc.rec is not None:
                self.svc.rec.control_in(event)
            return True
        p = BY_NAME.get(event.get("name")) if event.get("op") == "param" else None
        value = event.get("value")
        v = normalize(p, value) if p is not None and isinstance(value, int | float) else None
        if p is None or v is None:
            return False
        self.apply_param(p, v)
        return True

    def _apply(self, p: ParamDef, v) -> None:
        """Side effects of a live change beyond the configuration field itself."""
        nav = self.svc.nav
        if p.path.startswith("filter.imu."):
            if nav.filter is not None:
                nav.filter.set_process_noise(self.cfg.filter.imu)
        elif p.path == "filter.vision.enabled":
            if not v:
                nav.vision.reset()
                if nav.filter is not None:
                    nav.filter.drop_clone()
                self.svc.vision.reset()
                self._vision_announced = False
            self._statustext(f"vision {'enabled' if v else 'disabled'} by {p.name}", M.MAV_SEVERITY_NOTICE)

    # -- commands --------------------------------------------------------------------------------------
    def _command(self, msg, refusal: str | None) -> None:
        cmd, p1 = msg.command, msg.param1
        if not math.isfinite(p1):  # NaN/±inf would raise in round(); no command of ours takes them
            p1 = -1.0
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        result = M.MAV_RESULT_UNSUPPORTED
        if refusal is not None:
            result = M.MAV_RESULT_DENIED
            self._refused(msg, "command", refusal)
        elif cmd == RESET_COMMAND:
            if round(p1) != 1:
                result = M.MAV_RESULT_DENIED
            else:
                result = M.MAV_RESULT_ACCEPTED
                now = time.monotonic()
                if getattr(msg, "confirmation", 0) == 0 or now - self._last_reset_cmd > 2.0:  # not a retry
                    self._last_reset_cmd = now
                    self.counters["command.reset"] += 1
                    self.apply_reset(f"commanded by {src[0]}:{src[1]}")
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE and round(p1) == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            result = M.MAV_RESULT_ACCEPTED
        else:
            self.counters["command.unsupported"] += 1
        self.svc.send(M.MAVLink_command_ack_message(cmd, result, 0, 0, src[0], src[1]))
        if cmd == M.MAV_CMD_REQUEST_MESSAGE and result == M.MAV_RESULT_ACCEPTED:
            self.svc.send(self._autopilot_version())

    def _autopilot_version(self):
        caps = M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | (
            M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if self.bytewise
            else M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        z8 = [0] * 8
        return M.MAVLink_autopilot_version_message(caps, _version(), 0, 0, 0, z8, z8, z8, 0, 0, 0, [0] * 18)

    def _ftp_nak(self, msg) -> None:
        payload = bytes(msg.payload)
        seq, session, opcode = struct.unpack_from("<HBB", payload)
        err = FTP_ERR_FILE_NOT_FOUND if opcode in FTP_OPEN_OPS else FTP_ERR_UNKNOWN_COMMAND
        hdr = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_NAK, 1, opcode, 0, 0, 0) + bytes([err])
        self.counters["ftp.refused"] += 1
        self.svc.send(
            M.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(hdr) + [0] * (251 - len(hdr))
            )
        )

    # -- diagnostics -------------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """From the service's loop (about 20 Hz): NAMED_VALUE_FLOAT, vision state, endpoint upkeep."""
        if self.endpoint is not None:
            self.endpoint.tick(now)
        nav = self.svc.nav
        self._vision_state(nav)
        hz = self.cfg.diagnostics.named_value_hz
        if hz > 0 and now >= self._next_nval:
            self._next_nval = now + 1.0 / hz
            self._named_values(nav)

    def _vision_state(self, nav) -> None:
        """Announces the service's "vision active" (``health.VisionActivity``) turning on and off."""
        f = nav.filter
        if f is None:
            return
        vision = self.svc.vision
        active = vision.active(f.time_s)
        if active and not self._vision_announced:
            self._vision_announced = True
            self._statustext("vision fusing", M.MAV_SEVERITY_NOTICE)
        elif self._vision_announced and not active:
            self._vision_announced = False
            silent = vision.silent_s(f.time_s)
            if silent is not None:
                self._statustext(f"vision lost: none fused for {silent:.0f} s", M.MAV_SEVERITY_WARNING)

    def _on_status(self, st) -> None:
        if st.source == "vision" and "inliers" in st.extra:
            self._latest["CMP_VISINL"] = (st.time_s, st.extra["inliers"])
        name = {"vision": "CMP_VISNIS", "gps_pos": "CMP_GPSNIS"}.get(st.source)
        if name is not None and math.isfinite(st.nis):
            self._latest[name] = (st.time_s, st.nis)

    def _named_values(self, nav) -> None:
        """Heading σ [deg], and the latest vision inliers, vision NIS and GPS position NIS while recent."""
        f = nav.filter
        if f is None or f.time_s == self._nval_t:  # nothing new (the autopilot is silent)
            return
        self._nval_t = f.time_s
        t_ms = round(f.time_s * 1e3) & 0xFFFFFFFF
        values = []
        est = nav.estimate()
        if est is not None:
            values.append(("CMP_HDGSD", math.degrees(float(est.sd_euler_rad[2]))))
        recent = self.cfg.diagnostics.vision_lost_s
        values += [(k, v) for k, (t, v) in self._latest.items() if 0 <= f.time_s - t <= recent]
        for name, v in values:
            self.svc.send(M.MAVLink_named_value_float_message(t_ms, name.encode(), float(v)))

    def _statustext(self, text: str, severity: int) -> None:
        self.svc.say(text, severity)

    def _warn_limited(self, key: str, fmt: str, *args) -> None:
        now = time.monotonic()
        if now >= self._warn_next.get(key, 0.0):
            self._warn_next[key] = now + 10.0
            log.warning(fmt + " (further ones counted, reported every 10 s)", *args)


def make_ground_station(cfg) -> GroundStation:
    """Everything the daemon needs before its event loop: persisted parameters applied onto ``cfg`` (so the
    resolved configuration logged and recorded is the one that runs), the signing key, the endpoint bound.
    Raises ``ValueError`` with one line."""
    persisted = load_persisted(cfg)
    key = load_key(cfg.signing.key_file) if cfg.signing.enabled else None
    ground = GroundStation(cfg, ParamStore(cfg, persisted), key)
    g = cfg.gcs
    if g.enabled:
        ep = Endpoint(
            g.url,
            ground.on_gcs_message,
            counters=None,  # the service's, at bind()
            baud=g.baud,
            max_queue_bytes=int(g.max_queue_kb * 1024),
            peer_timeout_s=g.peer_timeout_s,
        )
        ep.open()
        ground.endpoint = ep
    return ground
