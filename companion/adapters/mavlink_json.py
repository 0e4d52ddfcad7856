"""MAVLink messages as JSON for the recording's decoded channels (``/mavlink/in/RAW_IMU``, ...): the message's own
fields in the message's own units (named in each field's schema description), so Foxglove can plot them; the raw
frames beside them stay what replay reads."""

from __future__ import annotations

import math

from companion.adapters.mavlink_dialect import mavlink

# Received messages worth a channel of their own: what the navigator reads, the references a flight is compared
# with, and what tells the autopilot's state. Anything else stays in the raw frames only (so a flood of unusual
# types cannot create channels without bound).
DECODED_IN = frozenset({
    "HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "STATUSTEXT", "TIMESYNC",
    "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU",
    "GPS_RAW_INT", "GPS2_RAW", "GPS_INPUT", "GLOBAL_POSITION_INT", "GPS_GLOBAL_ORIGIN", "HOME_POSITION",
    "ATTITUDE", "ATTITUDE_QUATERNION", "AHRS2", "AHRS3", "SIMSTATE", "EKF_STATUS_REPORT",
    "COMMAND_LONG", "COMMAND_ACK", "PARAM_SET", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST",
})  # fmt: skip

_INT = {"int8_t", "uint8_t", "int16_t", "uint16_t", "int32_t", "uint32_t", "int64_t", "uint64_t"}


def _field_schema(ftype: str, length: int, unit: str) -> dict:
    if ftype == "char":
        return {"type": "string"}
    item = {"type": "integer" if ftype in _INT else "number"}
    s = {"type": "array", "items": item, "maxItems": length} if length else dict(item)
    if unit:
        s["description"] = f"[{unit}]"
    return s


_SCHEMAS: dict[str, dict] = {}


def schema(mtype: str) -> dict | None:
    """The JSON schema of one message type (from pymavlink's definition), or None for a type it does not know."""
    s = _SCHEMAS.get(mtype)
    if s is not None:
        return s
    cls = mavlink.mavlink_map.get(getattr(mavlink, f"MAVLINK_MSG_ID_{mtype}", -1))
    if cls is None:
        return None
    units = getattr(cls, "fieldunits_by_name", {}) or {}
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # (in wire order)
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))  # (in declaration order)
    props = {
        "seq": {"type": "integer", "description": "the RawFrame sequence number of this frame"},
        "sys_id": {"type": "integer"},
        "comp_id": {"type": "integer"},
    }
    for name in cls.fieldnames:
        props[name] = _field_schema(types.get(name, "float"), lengths.get(name, 0), units.get(name, ""))
    s = {"type": "object", "title": f"mavlink.{mtype}", "properties": props}
    _SCHEMAS[mtype] = s
    return s


def _clean(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None  # JSON has no NaN
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, bytes | bytearray):
        return list(v)
    return v


_PLANS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {}


def _plan(msg) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(fields taken as they are: integers and text, fields that need _clean: floats, arrays) of a type."""
    mtype = msg.get_type()
    p = _PLANS.get(mtype)
    if p is None:
        lengths = dict(zip(msg.ordered_fieldnames, msg.array_lengths, strict=True))
        types = dict(zip(msg.fieldnames, msg.fieldtypes, strict=True))
        plain = tuple(n for n in msg.fieldnames if types[n] == "char" or (types[n] in _INT and not lengths[n]))
        p = _PLANS[mtype] = (plain, tuple(n for n in msg.fieldnames if n not in plain))
    return p


def to_json(msg, seq: int) -> dict:
    """One message's fields (and where it came from) as a JSON object."""
    plain, rest = _plan(msg)
    d = {"seq": seq, "sys_id": msg.get_srcSystem(), "comp_id": msg.get_srcComponent()}
    for name in plain:
        d[name] = getattr(msg, name)
    for name in rest:
        d[name] = _clean(getattr(msg, name))
    return d
