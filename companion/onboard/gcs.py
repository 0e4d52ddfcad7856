"""The companion's MAVLink front to the ground: a ground-station endpoint, the parameter protocol, commands,
diagnostics and signing. The service calls it from a few thin hooks (``CompanionService.ground``); it uses the
service through ``gcs_api.ServiceHooks`` only.

One concern a module: this one routes (who a frame is for, who may write) and wires the parts; ``gcs_forward``
carries frames (signing, the byte budget, our ground-station rates), ``gcs_params`` answers the parameter protocol
and the commands and carries out what they change, ``gcs_diagnostics`` sends NAMED_VALUE_FLOAT and the vision
announcements.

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
import time
from collections.abc import Callable

from companion.adapters.gcs_endpoint import Endpoint
from companion.adapters.mavlink_dialect import mavlink
from companion.adapters.signing import LinkSigning, load_key, message_ids
from companion.onboard.gcs_api import ServiceHooks
from companion.onboard.gcs_config import parse_ids
from companion.onboard.gcs_diagnostics import Diagnostics
from companion.onboard.gcs_forward import GcsForwarder
from companion.onboard.gcs_params import RESET_COMMAND, ParamsAndCommands, refused_counter  # noqa: F401
from companion.onboard.health import GCS_ENDPOINT_PREFIX, Gcs
from companion.onboard.params import ParamStore, load_persisted
from companion.onboard.status import LimitedWarnings

log = logging.getLogger("companion.onboard.gcs")

M = mavlink
# The requests we answer (when addressed to us), by message id
HANDLED = frozenset({
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, M.MAVLINK_MSG_ID_PARAM_REQUEST_READ, M.MAVLINK_MSG_ID_PARAM_SET,
    M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT, M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,
    M.MAVLINK_MSG_ID_SETUP_SIGNING,
})  # fmt: skip
# A verdict of the ground-station link's signature check → its counter
_RX_VERDICT = {"signed": Gcs.RX_SIGNED, "unsigned_allowed": Gcs.RX_UNSIGNED_ALLOWED,
               "unsigned": Gcs.RX_REJECTED_UNSIGNED, "bad_signature": Gcs.RX_REJECTED_BAD_SIGNATURE,
               "replayed": Gcs.RX_REJECTED_REPLAYED}  # fmt: skip
_RX_REJECTED = frozenset({"unsigned", "bad_signature", "replayed"})


class GroundStation:
    """See the module docstring. Built by :func:`make_ground_station`; bound to the service by :meth:`bind`.
    ``clock``: the host time of the byte budget and of our host-timed ground-station rates."""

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
        s = cfg.signing
        allow = message_ids(s.allow_unsigned)
        self._allow = allow
        gcs_signing = LinkSigning(key, 1, allow) if key is not None and s.gcs else None
        # Signatures of writes and commands on a link that does not check them itself (its own replay windows)
        self._write_signing = LinkSigning(key, 0) if key is not None else None
        self._ids = parse_ids(cfg.gcs.ground_station_ids)
        self.svc: ServiceHooks | None = None
        self.counters = None
        self.autopilot_type: int | None = None
        self.forward = GcsForwarder(cfg.gcs, cfg.outputs.component_id, endpoint, gcs_signing, None, clock)
        self.diagnostics = Diagnostics(cfg.diagnostics)
        self.control = ParamsAndCommands(cfg, params, self._bytewise, self._vision_off)
        self._warnings = LimitedWarnings(log)

    @classmethod
    def for_replay(cls, cfg, svc: ServiceHooks) -> GroundStation:
        """The part of a ground station a replay needs: it applies a recording's ``/control/in`` records
        (:meth:`apply_recorded`) to ``svc``; no endpoint, no signing, nothing persisted. Autopilot-link requests
        in the replayed stream are not answered again: what they did is in those records."""
        g = cls(cfg, ParamStore(cfg))
        g._use(svc)
        return g

    # -- wiring ----------------------------------------------------------------------------------------
    def _use(self, svc: ServiceHooks) -> None:
        self.svc = self.diagnostics.svc = self.control.svc = svc
        self.counters = self.forward.counters = svc.counters

    def bind(self, svc: ServiceHooks) -> None:
        self._use(svc)
        svc.add_status_listener(self.diagnostics.on_status)  # every aid-source record: none missed between ticks
        if self.endpoint is not None:
            self.endpoint.counters = svc.counters

    @property
    def endpoint(self) -> Endpoint | None:
        return self.forward.endpoint

    @endpoint.setter
    def endpoint(self, ep: Endpoint | None) -> None:
        self.forward.endpoint = ep

    @property
    def gcs_signing(self) -> LinkSigning | None:
        return self.forward.gcs_signing

    def attach_autopilot(self, conn) -> None:
        """A (re)opened autopilot link: pymavlink signs our messages and checks the autopilot's when asked to."""
        s = self.cfg.signing
        if self.key is None or not s.autopilot:
            return
        allow = self._allow
        conn.setup_signing(self.key, True, allow_unsigned_callback=lambda _mav, mid: mid in allow, link_id=0)
        self.forward.ap_signing = LinkSigning(self.key, 0, allow, state=conn.mav.signing)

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

    def _bytewise(self) -> bool:  # a bound method, not a lambda: the fuzzers pickle a warmed-up service
        return self.bytewise

    # -- the autopilot side (called for every frame from the autopilot) --------------------------------
    def from_autopilot(self, msg) -> bool:
        """Forward ``msg`` to the ground station; True when it was a request for us alone (handled here)."""
        mid = msg.get_msgId()
        if self.endpoint is not None and self.cfg.gcs.forward_autopilot:
            if self._exclusively_ours(msg):
                self.counters[Gcs.FWD_FOR_US] += 1  # an answer to our own command, or a request for us alone
            else:
                self.forward.to_gcs(msg.get_msgbuf(), mid, forwarded=True)
        if mid in HANDLED:
            return self._for_us(msg, lambda: self._refusal(msg, None, autopilot_link=True))
        if mid == 0 and msg.get_srcComponent() == 1:  # HEARTBEAT of an autopilot: its flavour sets the encoding
            self.autopilot_type = msg.autopilot
        return False

    # -- our own messages (called for every message the service sends) --------------------------------
    def own(self, msg) -> None:
        """One of our messages to the ground station, at its ground-station rate (``GcsForwarder.own``)."""
        self.forward.own(msg, self._sysid())

    # -- the ground-station side -------------------------------------------------------------------------
    def on_gcs_message(self, msg, source: str) -> bool:
        """One frame from the ground-station endpoint. True when it shows its sender is a ground station of ours
        (signing on: a good signature; off: any MAVLink frame): the endpoint then answers that address."""
        c = self.counters
        if msg.get_type() == "BAD_DATA":
            c[Gcs.RX_BAD_DATA] += 1
            return False
        verdict = None
        if self.gcs_signing is not None:
            verdict = self.gcs_signing.check(msg)
            c[_RX_VERDICT[verdict]] += 1
            if verdict in _RX_REJECTED:
                self._warnings.warn(
                    verdict, "rejected a %s %s from the ground station %s", verdict.replace("_", " "), msg.get_type(),
                    source,
                )  # fmt: skip
                return False
        c[Gcs.RX] += 1
        mid = msg.get_msgId()
        if mid in HANDLED:
            mine = self._for_us(msg, lambda: self._refusal(msg, verdict, autopilot_link=False))
        else:
            mine = self._exclusively_ours(msg)
        if mine:
            c[Gcs.RX_FOR_US] += 1
        elif self.cfg.gcs.relay_to_autopilot:
            svc = self.svc
            self.forward.to_autopilot(msg.get_msgbuf(), svc.conn, svc.link_up)
        return verdict in (None, "signed")

    def _refusal(self, msg, verdict: str | None, autopilot_link: bool) -> str | None:
        """Why a PARAM_SET or command in ``msg`` may not be carried out ("unsigned", "source"), or None (see the
        module docstring). ``verdict``: the ground-station link's own signature check, None where none ran."""
        if self._write_signing is not None:
            if verdict is None:
                if autopilot_link and self.forward.ap_signing is not None and msg.get_signed():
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
        self.counters[refused_counter(kind, why)] += 1
        reason = "not signed with our key" if why == "unsigned" else "not a ground station of gcs.ground_station_ids"
        src = f"{msg.get_srcSystem()}:{msg.get_srcComponent()}"
        self._warnings.warn(f"{kind}.{why}", "refused a %s from %s: %s", msg.get_type(), src, reason)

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
        control = self.control
        if t == "PARAM_REQUEST_LIST":
            control.param_list()
        elif t == "PARAM_REQUEST_READ":
            control.param_read(msg, exclusive)
        elif t == "PARAM_SET":
            control.param_set(msg, exclusive, refusal, self._refused)
        elif not exclusive:
            pass  # a broadcast command or FTP request is not ours to answer
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            read = msg.command == M.MAV_CMD_REQUEST_MESSAGE  # a read: open
            control.command(msg, None if read else refusal(), self._refused)
        elif t == "FILE_TRANSFER_PROTOCOL":
            control.ftp_nak(msg)
        elif t == "SETUP_SIGNING":
            self.counters[Gcs.SETUP_SIGNING_IGNORED] += 1
            self.svc.say("SETUP_SIGNING ignored: key comes from a file", M.MAV_SEVERITY_WARNING)
        return exclusive

    # -- what changes the navigator (``gcs_params``) ---------------------------------------------------------
    def apply_recorded(self, event: object) -> bool:
        """``ParamsAndCommands.apply_recorded``: one ``/control/in`` record of a replay."""
        return self.control.apply_recorded(event)

    def _vision_off(self) -> None:
        self.diagnostics.vision_announced = False

    # -- diagnostics -------------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """From the service's loop (about 20 Hz): NAMED_VALUE_FLOAT, vision state, endpoint upkeep."""
        if self.endpoint is not None:
            self.endpoint.tick(now)
        self.diagnostics.tick(now)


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
            prefix=GCS_ENDPOINT_PREFIX,
        )
        ep.open()
        ground.endpoint = ep
    return ground
