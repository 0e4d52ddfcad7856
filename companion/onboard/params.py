"""The companion's tunables as MAVLink parameters: names, units, ranges, the configuration field each one sets,
whether it applies live, and their persistence in the state directory.

A parameter set over MAVLink is validated, applied to the running service where that is safe (the filter reads
its noise, gates and vision switch at every use; process noise is rebuilt), stored in
``<state_directory>/params.json`` (written atomically: temporary file, fsync, rename), and loaded at the next
start on top of the TOML configuration. Parameters that only take effect at start (``live=False``) are stored and
reported with their new value, and announced as needing a restart.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import reprlib
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.onboard.config import ConfigError, default_state_directory, validate_schema
from companion.onboard.config_schema import SCHEMA, Spec

log = logging.getLogger("companion.onboard.params")

REAL32, INT32 = 9, 6  # MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32
FILE_NAME = "params.json"
FORMAT = "companion-params/1"


@dataclass(frozen=True)
class ParamDef:
    """A MAVLink parameter; its range and unit (:attr:`spec`) are those of its configuration key
    (onboard/config_schema.py)."""

    name: str  # ≤ 16 characters (PARAM_VALUE.param_id)
    path: str  # the ServiceConfig field it sets, dotted
    type: int  # REAL32 or INT32
    live: bool  # applied to the running service; else stored and used from the next start
    doc: str

    @property
    def spec(self) -> Spec:
        return SCHEMA.get(self.path, _SWITCH)


_SWITCH = Spec(0, 1)  # booleans in the configuration, INT32 0/1 here


# Index order is the PARAM_VALUE param_index; append only, so that ground stations' caches stay meaningful.
# One row a parameter: name, the configuration field it sets, type, "live" or from the next "start", what it is
# (an indented line goes on with the text above it).
_TABLE = """
CMP_GYR_NSD    filter.imu.gyro_noise_rps_per_sqrt_hz      REAL32 live    gyro white-noise density
CMP_ACC_NSD    filter.imu.accel_noise_mps2_per_sqrt_hz    REAL32 live    accelerometer white-noise density
CMP_GYR_BRW    filter.imu.gyro_bias_rw_rps_per_sqrt_s     REAL32 live    gyro bias random walk
CMP_ACC_BRW    filter.imu.accel_bias_rw_mps2_per_sqrt_s   REAL32 live    accelerometer bias random walk
CMP_GPS_GATE   filter.gps.gate_prob                       REAL32 live    χ² gate of GPS position and velocity
CMP_GPS_DELAY  gps.epoch_delay_s                          REAL32 live    assumed age of UNIX-stamped fixes on arrival
CMP_GPS_HZ     gps.rate_hz                                REAL32 live    GPS_RAW_INT rate requested
                                                                         (re-requested every request_interval_s)
CMP_VIS_EN     filter.vision.enabled                      INT32  live    fuse camera tracks (1) or not (0)
CMP_VIS_GATE   filter.vision.gate_prob                    REAL32 live    χ² gate of the vision update
CMP_VIS_NSCL   filter.vision.sigma_scale                  REAL32 live    factor on the trackers' pixel noise
CMP_VIS_MININL filter.vision.min_inliers                  INT32  live    fewest RANSAC inliers for a vision update
CMP_ATT_HZ     outputs.attitude_hz                        REAL32 live    ATTITUDE rate (sensor time)
CMP_VPE_HZ     outputs.vision_position_hz                 REAL32 live    VISION_POSITION/SPEED_ESTIMATE
                                                                         (and ODOMETRY) rate
CMP_ODOM_EN    outputs.odometry                           INT32  live    also send ODOMETRY
CMP_NVAL_HZ    diagnostics.named_value_hz                 REAL32 live    NAMED_VALUE_FLOAT diagnostics rate, 0 = off
CMP_IMU_HZ     imu.rate_hz                                REAL32 start   IMU rate requested from the autopilot
                                                                         (the IMU adapter is built with it at start)
"""


def _rows(table: str) -> tuple[ParamDef, ...]:
    types = {"REAL32": REAL32, "INT32": INT32}
    rows: list[list[str]] = []
    for line in table.strip("\n").splitlines():
        if line.startswith(" "):
            rows[-1][4] += " " + line.strip()
        else:
            rows.append(line.split(maxsplit=4))
    return tuple(ParamDef(n, path, types[k], {"live": True, "start": False}[w], doc) for n, path, k, w, doc in rows)


PARAMS: tuple[ParamDef, ...] = _rows(_TABLE)
BY_NAME = {p.name: p for p in PARAMS}
assert all(len(p.name) <= 16 for p in PARAMS) and len(BY_NAME) == len(PARAMS)
assert all(p.path in SCHEMA or p.type == INT32 for p in PARAMS)  # only the switches lack a schema entry


def _get(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _set(obj: Any, path: str, value: Any) -> None:
    *parents, leaf = path.split(".")
    for part in parents:
        obj = getattr(obj, part)
    setattr(obj, leaf, value)


def float32(x: float) -> float:
    """The shortest decimal that a float32 carries: what a ground station typed (0.002, not 0.0020000000949...)."""
    return float(str(np.float32(x)))


def normalize(p: ParamDef, value: Any) -> float | int | None:
    """``value`` as the parameter's type when it is a finite number in its key's range, else None. Integers of
    any size are compared as they are (a float() of a 400-digit one would overflow)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or p.spec.problem(value) is not None:
        return None
    if p.type == INT32:
        if isinstance(value, float) and not value.is_integer():
            return None
        v: float | int = round(value)
    else:
        v = float32(value)  # in range, so no float32 overflow; rounding may leave it just outside
    return v if p.spec.problem(v) is None else None


def encode(p: ParamDef, value: float | int, bytewise: bool) -> float:
    """PARAM_VALUE.param_value: REAL32 as is; INT32 as the float of the integer (C cast, ArduPilot) or the
    integer's four bytes read as a float (bytewise, PX4)."""
    if p.type == INT32 and bytewise:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode(p: ParamDef, wire: float, bytewise: bool) -> float:
    if p.type == INT32 and bytewise:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def config_value(cfg: Any, p: ParamDef) -> float | int:
    v = _get(cfg, p.path)
    return int(v) if p.type == INT32 else float(v)


def _to_field(p: ParamDef, value: float | int, current: Any) -> Any:
    if isinstance(current, bool):
        return bool(value)
    if isinstance(current, int):
        return int(value)
    return float(value)


def load_persisted(cfg: Any) -> dict[str, float | int]:
    """Apply ``<state_directory>/params.json`` onto ``cfg`` (before anything reads it) and return what it held.

    A damaged file, unknown names and out-of-range values are logged and skipped: a daemon must start."""
    path = params_path(cfg)
    try:
        table = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as e:
        log.warning("ignoring persisted parameters %s, using the configuration's values: %s", path, e)
        return {}
    except RecursionError:  # json recurses per nesting level: [[[[... a thousand deep
        log.warning("ignoring persisted parameters %s, using the configuration's values: nested too deeply", path)
        return {}
    values = table.get("params") if isinstance(table, dict) else None
    if not isinstance(values, dict):
        log.warning("ignoring persisted parameters %s: no 'params' table", path)
        return {}
    out: dict[str, float | int] = {}
    for name, raw in values.items():
        p = BY_NAME.get(name)
        v = normalize(p, raw) if p is not None else None
        if v is None:
            log.warning("ignoring persisted parameter %s = %s (unknown or out of range)", name, reprlib.repr(raw))
            continue
        out[name] = v
    # Each value is in its range; together with the TOML they must still hold what ranges cannot say (e.g. an IMU
    # gap threshold longer than one IMU period), or the daemon would start on a configuration the loader refuses.
    trial = copy.deepcopy(cfg)
    for name, v in out.items():
        p = BY_NAME[name]
        _set(trial, p.path, _to_field(p, v, _get(trial, p.path)))
    try:
        validate_schema(trial)
    except ConfigError as e:
        log.warning("ignoring persisted parameters %s, using the configuration's values: %s", path, e)
        return {}
    for name, v in out.items():
        p = BY_NAME[name]
        _set(cfg, p.path, _to_field(p, v, _get(cfg, p.path)))
    if out:
        log.info("persisted parameters from %s: %s", path, ", ".join(f"{k}={v:g}" for k, v in out.items()))
    return out


def params_path(cfg: Any) -> Path:
    """``<state_directory>/params.json``; an unresolved ``state_directory`` ("", a configuration built in code or
    from a table) means the default one, never the working directory."""
    return Path(cfg.state_directory or default_state_directory()) / FILE_NAME


class ParamStore:
    """Current values (those of the running service, or pending ones for restart parameters) and persistence."""

    def __init__(self, cfg: Any, persisted: dict[str, float | int] | None = None) -> None:
        self.cfg = cfg
        self.path = params_path(cfg)
        self.overrides: dict[str, float | int] = dict(persisted or {})  # what params.json holds
        self.pending: dict[str, float | int] = {}  # restart parameters set since start

    def __len__(self) -> int:
        return len(PARAMS)

    def value(self, p: ParamDef) -> float | int:
        if p.name in self.pending:
            return self.pending[p.name]
        return config_value(self.cfg, p)

    def set(self, p: ParamDef, value: float | int) -> bool:
        """Store a validated value; True when it changed. Applies it to the configuration when live."""
        if value == self.value(p):
            return False
        if p.live:
            _set(self.cfg, p.path, _to_field(p, value, _get(self.cfg, p.path)))
        else:
            self.pending[p.name] = value
        self.overrides[p.name] = value
        return True

    def save(self) -> None:
        """Write params.json atomically. Raises OSError."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        data = json.dumps({"format": FORMAT, "params": dict(sorted(self.overrides.items()))}, indent=1) + "\n"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        try:  # the rename itself survives a power cut only once the directory is on disk
            dfd = os.open(self.path.parent, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
