"""The ground station's writes and commands: the MAVLink parameter protocol (list, read, set), the commands
addressed to us (the filter reset, AUTOPILOT_VERSION, MAVLink FTP refused) and what they change in the navigator.

Who may write is decided before these are called (``GroundStation``'s authorization): here a refusal is
answered, a permitted change is validated, recorded (the recording's ``/control/in``) and carried out."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from importlib import metadata

from companion.adapters.mavlink_dialect import mavlink
from companion.nav.types import EventLevel
from companion.onboard.gcs_api import ServiceHooks
from companion.onboard.health import Gcs
from companion.onboard.params import BY_NAME, PARAMS, ParamDef, ParamStore, decode, encode, normalize

M = mavlink
RESET_COMMAND = M.MAV_CMD_USER_1
RESET_RETRY_S = 2.0  # a repeated reset (confirmation > 0) within this much host time is a retry of the last one
FTP_NAK, FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 129, 7, 10
FTP_OPEN_OPS = (4, 6, 11, 15)  # OpenFileRO, CreateFile, OpenFileWO, BurstReadFile
_REFUSED = {
    ("params", "unsigned"): Gcs.PARAMS_REFUSED_UNSIGNED,
    ("params", "source"): Gcs.PARAMS_REFUSED_SOURCE,
    ("command", "unsigned"): Gcs.COMMAND_REFUSED_UNSIGNED,
    ("command", "source"): Gcs.COMMAND_REFUSED_SOURCE,
}


def _version() -> int:
    try:
        v = metadata.version("companion")
    except metadata.PackageNotFoundError:
        v = "0.0.0"
    parts = [int(x) if x.isdigit() else 0 for x in [*v.split("."), "0", "0"][:3]]
    return parts[0] << 24 | parts[1] << 16 | parts[2] << 8 | M.FIRMWARE_VERSION_TYPE_DEV


def refused_counter(kind: str, why: str) -> Gcs:
    """The counter of a ``kind`` ("params", "command") refused because ``why`` ("unsigned", "source")."""
    return _REFUSED[(kind, why)]


class ParamsAndCommands:
    """``svc``: the service (:class:`ServiceHooks`); ``params``: the parameter store; ``bytewise()``: the INT32
    encoding in use; ``on_vision_off()``: the ground station's own state to forget when vision is switched off."""

    def __init__(
        self, cfg, params: ParamStore, bytewise: Callable[[], bool], on_vision_off: Callable[[], None]
    ) -> None:
        self.cfg = cfg
        self.params = params
        self.svc: ServiceHooks | None = None
        self._bytewise = bytewise
        self._on_vision_off = on_vision_off
        self._last_reset_cmd = -math.inf

    # -- parameters --------------------------------------------------------------------------------------
    def _param_value(self, p: ParamDef, index: int):
        v = encode(p, self.params.value(p), self._bytewise())
        return M.MAVLink_param_value_message(p.name.encode(), v, p.type, len(PARAMS), index)

    def param_list(self) -> None:
        self.svc.counters[Gcs.PARAMS_LIST] += 1
        for i, p in enumerate(PARAMS):
            self.svc.send(self._param_value(p, i))

    def param_read(self, msg, exclusive: bool) -> None:
        c = self.svc.counters
        i = msg.param_index
        if i != -1:  # by index (the name is then ignored, says the protocol)
            if exclusive and 0 <= i < len(PARAMS):  # an index means something only to the component addressed
                c[Gcs.PARAMS_READ] += 1
                self.svc.send(self._param_value(PARAMS[i], i))
            return
        p = BY_NAME.get(msg.param_id)
        if p is None:
            if exclusive:
                c[Gcs.PARAMS_UNKNOWN] += 1
            return
        c[Gcs.PARAMS_READ] += 1
        self.svc.send(self._param_value(p, PARAMS.index(p)))

    def param_set(self, msg, exclusive: bool, refusal: Callable[[], str | None],
                  refused: Callable[[object, str, str], None]) -> None:  # fmt: skip
        """A PARAM_SET for us: ``refusal()`` says why it may not be carried out (None: it may), ``refused(msg,
        kind, why)`` counts and logs a refusal. Answered with PARAM_VALUE, accepted or not."""
        svc, c = self.svc, self.svc.counters
        p = BY_NAME.get(msg.param_id)
        if p is None:
            if exclusive:
                c[Gcs.PARAMS_UNKNOWN] += 1
            return
        wire = decode(p, msg.param_value, self._bytewise())
        v = normalize(p, wire)
        why = refusal()
        if why is not None:
            refused(msg, "params", why)
        elif v is None:
            c[Gcs.PARAMS_REJECTED] += 1
            svc.say(f"{p.name} {wire:g} refused: {p.spec.lo:g}..{p.spec.hi:g}", M.MAV_SEVERITY_WARNING)
        elif self.apply_param(p, v):
            c[Gcs.PARAMS_SET] += 1
            try:
                self.params.save()
            except OSError as e:
                c[Gcs.PARAMS_SAVE_FAILED] += 1
                svc.say(f"params not saved: {e.strerror}", M.MAV_SEVERITY_ERROR)
            svc.say(f"{p.name} = {v:g}" if p.live else f"{p.name} = {v:g} after a restart", M.MAV_SEVERITY_NOTICE)
        svc.send(self._param_value(p, PARAMS.index(p)))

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
                self._on_vision_off()
            self.svc.say(f"vision {'enabled' if v else 'disabled'} by {p.name}", M.MAV_SEVERITY_NOTICE)

    # -- commands --------------------------------------------------------------------------------------
    def command(self, msg, refusal: str | None, refused: Callable[[object, str, str], None]) -> None:
        """A COMMAND_LONG/INT for us; ``refusal``: why it may not be carried out (None: it may). Acknowledged."""
        svc, c = self.svc, self.svc.counters
        cmd, p1 = msg.command, msg.param1
        if not math.isfinite(p1):  # NaN/±inf would raise in round(); no command of ours takes them
            p1 = -1.0
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        result = M.MAV_RESULT_UNSUPPORTED
        if refusal is not None:
            result = M.MAV_RESULT_DENIED
            refused(msg, "command", refusal)
        elif cmd == RESET_COMMAND:
            if round(p1) != 1:
                result = M.MAV_RESULT_DENIED
            else:
                result = M.MAV_RESULT_ACCEPTED
                now = time.monotonic()
                if getattr(msg, "confirmation", 0) == 0 or now - self._last_reset_cmd > RESET_RETRY_S:  # not a retry
                    self._last_reset_cmd = now
                    c[Gcs.COMMAND_RESET] += 1
                    self.apply_reset(f"commanded by {src[0]}:{src[1]}")
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE and round(p1) == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            result = M.MAV_RESULT_ACCEPTED
        else:
            c[Gcs.COMMAND_UNSUPPORTED] += 1
        svc.send(M.MAVLink_command_ack_message(cmd, result, 0, 0, src[0], src[1]))
        if cmd == M.MAV_CMD_REQUEST_MESSAGE and result == M.MAV_RESULT_ACCEPTED:
            svc.send(self._autopilot_version())

    def _autopilot_version(self):
        caps = M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | (
            M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if self._bytewise()
            else M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        z8 = [0] * 8
        return M.MAVLink_autopilot_version_message(caps, _version(), 0, 0, 0, z8, z8, z8, 0, 0, 0, [0] * 18)

    def ftp_nak(self, msg) -> None:
        """A MAVLink FTP request: refused with a NAK (we have no files), so that a ground station trying FTP first
        for parameters falls back at once to PARAM_REQUEST_LIST."""
        payload = bytes(msg.payload)
        seq, session, opcode = struct.unpack_from("<HBB", payload)
        err = FTP_ERR_FILE_NOT_FOUND if opcode in FTP_OPEN_OPS else FTP_ERR_UNKNOWN_COMMAND
        hdr = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_NAK, 1, opcode, 0, 0, 0) + bytes([err])
        self.svc.counters[Gcs.FTP_REFUSED] += 1
        self.svc.send(
            M.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(hdr) + [0] * (251 - len(hdr))
            )
        )
