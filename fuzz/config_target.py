"""Fuzz target 3: the configuration loaders. ``load_config`` (companion.toml), ``config_from_dict`` (the table stored
in a recording) and ``load_camera_config`` (camera.toml) get random TOML text, damaged TOML, and random nested tables
drawn from the real schema with wrong types, out-of-range and non-finite values, huge integers, unknown keys and
tables where scalars belong (and the other way round), written out as TOML.

Property checked by :func:`run_case`: the loader returns a configuration or raises ``ConfigError`` whose message is
one non-empty line naming a key (or the file); no other exception. An accepted service configuration builds a
``CompanionService`` that packs its rate requests, every MAVLink parameter's value is one the parameter protocol
accepts, numbers are finite with a schema entry each (companion/onboard/config_schema.py), the camera rotation is one;
an accepted camera configuration undistorts a point.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.camera.config import CameraWorkerConfig, load_camera_config
from companion.onboard.config import ConfigError, ServiceConfig, config_from_dict, load_config

from .common import Reader, scratch_dir

TARGETS = ("service", "service_dict", "camera")
# Wrong types for any key: every TOML value kind, and the awkward members of each.
POOL = (
    "", "x", "RAW_IMU", "tcp/127.0.0.1:7447", "udpin:127.0.0.1:14550", "/dev/ttyS0", "a\nb", "\x7f", "é", " " * 3,
    0, 1, -1, 2, 255, 256, 65536, 2**31, 2**63, 2**64, -(2**63), 10**400, -(10**400),
    0.0, -0.0, 0.5, -1.5, 1e-320, 1e300, 1.7976931348623157e308, math.nan, math.inf, -math.inf,
    True, False, [], [1], [1, 2, 3], [1.0, math.nan, 2.0], ["a", 1], [[1, 0, 0], [0, 1, 0], [0, 0, 1]], [[1, 2], [3]],
    [[[]]], [[0, 0, 0], [0, 0, 0], [0, 0, 0]], [[1, 0, 0], [0, 1, 0], [0, 0, -1]], [[0, 1, 0], [0, 0, 1], [1, 0, 1e-9]],
    {}, {"a": 1}, {"x": {"y": []}}, datetime.datetime(2024, 1, 2, 3, 4, 5), datetime.date(2024, 1, 2),
    datetime.time(1, 2, 3),
)  # fmt: skip
NUMBERS = (0, -1, 1, 2, 3, 10, 16, 255, 500, 501, 1000, 65535, 65536, 70000, 2**31, 2**32, 10**400, 0.0, -0.0,
           1e-33, 1e-9, 0.005, 0.999999, 1.5, 20.000001, 1e9, math.nan, math.inf, -math.inf, -1e-300)  # fmt: skip
STRINGS = (
    "", "none", "radtan", "equidistant", "peer", "client", "auto", "c_cast", "bytewise", "HIGHRES_IMU", "SCALED_IMU3",
    "RADIO_STATUS", "NOT_A_MESSAGE", "tcp/127.0.0.1:7447", "bad endpoint", "udpout:127.0.0.1:14550",
    "udpin:0.0.0.0:14551", "tcp:127.0.0.1:99999", "/dev/ttyUSB0", "uav/1", "uav1", "dir:/nonexistent",
)  # fmt: skip
UNKNOWN_KEYS = ("bogus", "Rate_hz", "imu ", "", "a.b", "ü", "'", '"', "\n", "filter", "imu", "x" * 60)


@dataclass
class Case:
    target: str = "service"
    table: dict = field(default_factory=dict)
    text: str | None = None  # TOML text as is (None: the table written out)
    raw: bytes | None = None  # file contents as bytes (invalid UTF-8 possible)


# -- TOML writing --------------------------------------------------------------------------------------------------
def _key(k: str) -> str:
    if k and all(ch.isascii() and (ch.isalnum() or ch in "_-") for ch in k):
        return k
    return _string(k)


def _string(s: str) -> str:
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        r = repr(v)
        return r if any(c in r for c in ".e") else r + ".0"
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, datetime.datetime | datetime.date | datetime.time):
        return v.isoformat()
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(table: dict) -> str:
    """Top-level scalars first, then one [section] per sub-table (nested ones as inline tables)."""
    lines, sections = [], []
    for k, v in table.items():
        if isinstance(v, dict):
            sections.append((k, v))
        else:
            lines.append(f"{_key(k)} = {toml_value(v)}")
    for k, v in sections:
        lines.append(f"\n[{_key(k)}]")
        lines.extend(f"{_key(str(kk))} = {toml_value(vv)}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"


# -- tables from the schema ----------------------------------------------------------------------------------------
def _leaf(r: Reader, current, hint):
    """A value for a leaf field: usually of its own type (edge values), sometimes of any other."""
    mode = r.below(8)
    if mode == 0:
        return r.choice(POOL)
    if isinstance(current, bool):
        return r.chance(1, 2) if mode < 6 else r.choice(POOL)
    if isinstance(current, int | float):
        return r.choice(NUMBERS) if mode < 5 else (r.float64() if mode == 5 else r.int_in(-(2**70), 2**70))
    if isinstance(current, str):
        return r.choice(STRINGS) if mode < 5 else r.blob(12).decode("latin-1")
    if isinstance(current, np.ndarray | tuple | list):
        base = np.asarray(current, dtype=object).tolist() if len(np.shape(current)) else []
        if mode < 3 and base:
            flat = list(np.ravel(np.asarray(current, dtype=float))) if not isinstance(current, list) else base
            i = r.below(max(1, len(flat)))
            if isinstance(current, np.ndarray):
                flat = np.array(current, dtype=float).reshape(-1).tolist()
                flat[i % len(flat)] = r.choice(NUMBERS)
                return np.array(flat, dtype=object).reshape(current.shape).tolist()
            out = list(base)
            out[i % len(out)] = r.choice((*NUMBERS, *STRINGS))
            return out
        if mode < 5:
            return [r.choice((*NUMBERS, *STRINGS)) for _ in range(r.below(6))]
        return r.choice(POOL)
    return r.choice(POOL)


def random_table(r: Reader, obj, depth: int = 0) -> dict:
    """Keys of ``obj``'s dataclass (each with probability ~1/4), plus now and then an unknown one."""
    out: dict = {}
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        if not r.chance(64):
            continue
        current = getattr(obj, f.name)
        if dataclasses.is_dataclass(current):
            out[f.name] = random_table(r, current, depth + 1) if r.below(6) else r.choice(POOL)
        else:
            out[f.name] = _leaf(r, current, hints[f.name])
    if r.chance(24):
        out[r.choice(UNKNOWN_KEYS)] = r.choice(POOL)
    return out


def _mutate_text(r: Reader, text: str) -> bytes:
    b = text.encode()
    for _ in range(1 + r.below(4)):
        op, pos = r.below(6), r.uint(2)
        i = pos % (len(b) + 1)
        if op == 0:
            b = b[:i] + r.blob(6) + b[i:]
        elif op == 1:
            b = b[:i] + b[i + 1 + r.below(8) :]
        elif op == 2 and b:
            b = b[: i % len(b)] + bytes([b[i % len(b)] ^ (r.u8() or 1)]) + b[i % len(b) + 1 :]
        elif op == 3:
            b = b[:i] + r.choice((b"[", b"]", b"=", b'"', b"'''", b"\n", b"[[x]]", b"{", b".", b"#", b"\\u")) + b[i:]
        elif op == 4:
            b = b[:i] + (b"[" * (1 + r.below(1200)) if r.chance(1, 2) else b"1" * (4200 + r.below(200))) + b[i:]
        else:
            b = b + b[: i % (len(b) + 1)]
    return b


def case_from_bytes(data: bytes) -> Case:
    r = Reader(data)
    target = r.choice(TARGETS)
    root = CameraWorkerConfig() if target == "camera" else ServiceConfig()
    mode = r.below(8)
    if mode == 0:
        return Case(target, raw=r.blob(300))
    table = random_table(r, root)
    if target == "service_dict" or mode < 5:
        return Case(target, table)
    text = to_toml(table)
    return Case(target, table, raw=_mutate_text(r, text))


# -- running -------------------------------------------------------------------------------------------------------
def _tmp_file() -> Path:
    return Path(scratch_dir("companion-fuzz-config-")) / "fuzz.toml"


def _paths(table: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in table.items():
        name = f"{prefix}{k}"
        out.append(name)
        if isinstance(v, dict):
            out.extend(_paths(v, name + "."))
    return out


_SCHEMA_PATHS: dict[str, list[str]] = {}


def _schema_paths(target: str) -> list[str]:
    if target not in _SCHEMA_PATHS:

        def walk(obj, prefix):
            out = []
            for f in dataclasses.fields(obj):
                out.append(prefix + f.name)
                v = getattr(obj, f.name)
                if dataclasses.is_dataclass(v):
                    out.extend(walk(v, prefix + f.name + "."))
            return out

        _SCHEMA_PATHS[target] = walk(CameraWorkerConfig() if target == "camera" else ServiceConfig(), "")
    return _SCHEMA_PATHS[target]


def check_message(msg: str, case: Case, path: Path | None) -> None:
    assert msg and "\n" not in msg and "\r" not in msg, f"not one line: {msg!r}"
    if path is not None and str(path) in msg:
        return
    if case.raw is not None:  # damaged text: the keys are whatever the damage made of them; one must be quoted
        assert re.search(r"'[^']*'|\"[^\"]*\"", msg), f"names no key: {msg!r}"
        return
    names = [*_paths(case.table), *_schema_paths(case.target)]
    assert any(repr(n)[1:-1] in msg for n in names), f"names no key: {msg!r}"


def run_case(case: Case):
    """Load the case; return the configuration or None (refused with a good ConfigError)."""
    path = None
    try:
        if case.target == "service_dict":
            cfg = config_from_dict(case.table)
        else:
            path = _tmp_file()
            path.write_bytes(case.raw if case.raw is not None else to_toml(case.table).encode())
            cfg = (load_camera_config if case.target == "camera" else load_config)(path)
    except ConfigError as e:
        check_message(str(e), case, path)
        return None
    accepted(cfg)
    return cfg


def accepted(cfg) -> None:
    if isinstance(cfg, CameraWorkerConfig):
        cam = cfg.camera
        cam.undistort(np.array([[cam.cx_px, cam.cy_px], [0.0, 0.0]]))
        return
    from companion.onboard.config import as_json, leaves
    from companion.onboard.config_schema import SCHEMA
    from companion.onboard.params import PARAMS, config_value, normalize
    from companion.onboard.service import CompanionService

    from .mavlink_target import MemLink

    as_json(cfg)
    svc = CompanionService(cfg, MemLink())
    svc.target_system = 1
    svc.request_streams()  # SET_MESSAGE_INTERVAL packs 1e6/rate as a float32
    # The values the configuration's consumers need, whatever the schema says: one table for all of them.
    for p in PARAMS:  # every parameter's value is one the parameter protocol accepts
        assert normalize(p, config_value(cfg, p)) is not None, (p.name, config_value(cfg, p))
    assert 0 <= cfg.recording.foxglove_port <= 65535  # a u16 where Foxglove binds it
    C = cfg.filter.vision.C_b_c
    assert np.allclose(C @ C.T, np.eye(3), atol=1e-6) and np.linalg.det(C) > 0
    assert cfg.filter.vision.min_inliers >= 2 and cfg.filter.max_imu_gap_s > 1.0 / cfg.imu.rate_hz
    for key, v in leaves(cfg):  # every number finite, each with its schema entry
        assert key in SCHEMA and np.all(np.isfinite(np.asarray(v, dtype=float))), key


def fuzz_one(data: bytes) -> None:
    run_case(case_from_bytes(data))
