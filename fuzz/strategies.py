"""Hypothesis strategies for the three fuzz targets (tests/test_fuzz.py): the same structured inputs the byte
decoders of the targets make, drawn natively so that hypothesis shrinks a failure to a readable program."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from hypothesis import strategies as st

from . import mavlink_target as mt
from .common import ADVERSARIAL_FLOAT32, ADVERSARIAL_FLOAT64, INT_RANGES, adversarial_ints

# -- MAVLink -----------------------------------------------------------------------------------------------------
_float32 = st.one_of(st.sampled_from(ADVERSARIAL_FLOAT32), st.floats(width=32))


def _field_value(ctype: str, length: int) -> st.SearchStrategy:
    if ctype == "char":
        return st.one_of(st.sampled_from(mt.PARAM_NAMES), st.binary(max_size=max(1, length)))
    if ctype in ("float", "double"):
        elem = _float32
    else:
        lo, hi = INT_RANGES[ctype]
        elem = st.one_of(st.sampled_from(adversarial_ints(lo, hi)), st.integers(lo, hi))
    return st.lists(elem, min_size=length, max_size=length) if length else elem


def _fields(name: str) -> st.SearchStrategy:
    return st.fixed_dictionaries({}, optional={f: _field_value(t, n) for f, t, n in mt.field_specs(name)})


def _message_op(kind: str, name: str) -> st.SearchStrategy:
    if kind in ("imu", "other_imu"):
        times = st.sampled_from(mt.IMU_TIME_TOKENS)
    elif kind == "gps":
        times = st.sampled_from(mt.GPS_TIME_TOKENS)
    else:
        times = st.just(("step", 0))
    fields = _fields(name)
    if kind in ("param_set", "param_request_read"):
        fields = st.tuples(fields, st.sampled_from(mt.PARAM_NAMES)).map(lambda x: {"param_id": x[1], **x[0]})
    if kind in ("command_long", "command_int"):
        fields = st.tuples(fields, st.sampled_from(mt.COMMANDS)).map(lambda x: {"command": x[1], **x[0]})
    return st.builds(
        mt.Op, st.just(kind), st.just(name), fields, st.sampled_from(mt.SOURCES), times,
        st.sampled_from(mt.MANGLES), st.binary(max_size=16),
    )  # fmt: skip


def _any_op() -> st.SearchStrategy:
    ids = st.one_of(st.sampled_from(sorted(mt.M.mavlink_map)), st.integers(0, 2**24 - 1))
    fields = st.fixed_dictionaries({"msgid": ids, "seq": st.integers(0, 255), "crc_extra": st.integers(0, 255)})
    return st.builds(mt.Op, st.just("any"), st.just(""), fields, st.sampled_from(mt.SOURCES), st.just(("step", 0)),
                     st.sampled_from(mt.MANGLES), st.binary(max_size=80))  # fmt: skip


def mavlink_programs(max_ops: int = 24) -> st.SearchStrategy:
    """Programs for :func:`fuzz.mavlink_target.run_program`: byte soup, frame-like garbage, any message with a
    valid CRC, and adversarial frames of every message the service acts on, in any order."""

    def for_imu(imu_message: str) -> st.SearchStrategy:
        imu = _message_op("imu", imu_message)
        spikes = st.sampled_from([mt.spike_fields(imu_message, k) for k in (1, -1)])
        spike = st.builds(
            mt.Op, st.just("imu"), st.just(imu_message), spikes, st.just((1, 1)), st.just(("step", 10_000))
        )
        others = [_message_op(k, mt.KIND_MESSAGE[k]) for k in mt.KIND_MESSAGE]
        other_imu = st.sampled_from(mt.IMU_MESSAGES).flatmap(lambda n: _message_op("other_imu", n))
        raw = st.builds(mt.Op, st.just("raw"), data=st.binary(min_size=1, max_size=64))
        garbage = st.builds(mt.Op, st.just("frame_garbage"), data=st.binary(max_size=48))
        op = st.one_of(imu, imu, imu, imu, spike, *others, other_imu, _any_op(), raw, garbage)
        sent = st.tuples(op, st.sampled_from(mt.UDP_SENDERS)).map(lambda t: dataclasses.replace(t[0], addr=t[1]))
        return st.builds(mt.Program, st.just(imu_message), st.booleans(), st.lists(sent, max_size=max_ops),
                         udp=st.booleans())  # fmt: skip

    return st.sampled_from(mt.IMU_MESSAGES).flatmap(for_imu)


# -- tracks --------------------------------------------------------------------------------------------------------
_float64 = st.one_of(st.sampled_from(ADVERSARIAL_FLOAT64), st.floats(), st.floats(-2.0, 2.0))
_u64 = st.one_of(st.sampled_from((0, 1, 2**32, 2**63 - 1, 2**63, 2**64 - 1)), st.integers(0, 2**64 - 1))


@st.composite
def track_messages(draw, max_tracks: int = 40) -> bytes:
    """Serialized FeatureTracks with every field drawn (ragged arrays, duplicate and 64-bit ids included), now and
    then concatenated with random bytes (protobuf merges or rejects them)."""
    from companion.proto import tracks_pb2

    n = draw(st.integers(0, max_tracks))
    m = tracks_pb2.FeatureTracks(
        version=draw(st.sampled_from((1, 1, 1, 0, 2, 2**32 - 1))),
        time_usec=draw(_u64),
        camera_id=draw(st.integers(0, 2**32 - 1)),
        seq=draw(_u64),
        sigma_px=draw(_float64),
        fx_px=draw(_float64),
        fy_px=draw(_float64),
        source=draw(st.text(max_size=8)),
    )
    m.track_id.extend(draw(st.lists(_u64, min_size=n, max_size=n + draw(st.integers(0, 1)))))
    m.u.extend(draw(st.lists(_float64, min_size=n, max_size=n)))
    m.v.extend(draw(st.lists(_float64, min_size=n, max_size=n + draw(st.integers(0, 1)))))
    b = m.SerializeToString()
    return b + draw(st.binary(max_size=8)) if draw(st.booleans()) else b


@st.composite
def track_frames_for_navigator(draw):
    """(ids, uv, sigma_norm) of a frame the decoder accepts: finite but extreme coordinates and σ."""
    n = draw(st.integers(0, 30))
    ids = np.array(draw(st.lists(st.integers(-(2**63), 2**63 - 1), min_size=n, max_size=n, unique=True)), np.int64)
    coord = st.one_of(st.floats(-1.0, 1.0), st.sampled_from((0.0, 1e-300, 1e300, -1e300, 1e15, 5e-324)))
    uv = np.array(draw(st.lists(st.tuples(coord, coord), min_size=n, max_size=n)), dtype=float).reshape(n, 2)
    sigma = draw(st.one_of(st.sampled_from((1e-300, 1e-195, 1e-9, 2.3e-3, 1.0, 1e30)), st.floats(1e-12, 1.0)))
    return ids, uv, sigma


# -- configuration -------------------------------------------------------------------------------------------------
_scalar = st.one_of(
    st.integers(), st.sampled_from((10**400, -(10**400), 2**63, 2**64)), st.floats(), st.booleans(),
    st.text(max_size=12), st.sampled_from(("RAW_IMU", "tcp/127.0.0.1:7447", "udpin:127.0.0.1:14550", "radtan")),
)  # fmt: skip
_toml_value = st.recursive(
    _scalar,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8,
)


def _schema_table(obj, depth: int = 0) -> st.SearchStrategy:
    """Tables keyed by the real schema of ``obj`` (each key optional), values of any TOML kind, or a nested table
    of the right shape; plus now and then an unknown key."""
    optional = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v) and depth < 3:
            optional[f.name] = st.one_of(_schema_table(v, depth + 1), _scalar)
        elif isinstance(v, bool):
            optional[f.name] = st.one_of(st.booleans(), _toml_value)
        elif isinstance(v, int | float):
            num = st.one_of(st.floats(), st.integers(-(2**70), 2**70), st.sampled_from((0, -1, 0.0, math.inf, 10**400)))
            optional[f.name] = st.one_of(num, _toml_value)
        elif isinstance(v, np.ndarray):
            row = st.lists(st.one_of(st.floats(), st.integers(-3, 3)), min_size=3, max_size=3)
            optional[f.name] = st.one_of(st.lists(row, min_size=3, max_size=3), _toml_value)
        else:
            optional[f.name] = _toml_value
    table = st.fixed_dictionaries({}, optional=optional)
    extra = st.dictionaries(st.text(max_size=6), _scalar, max_size=1)
    return st.tuples(table, extra, st.integers(0, 7)).map(lambda t: {**t[0], **t[1]} if t[2] == 0 else t[0])


def service_tables() -> st.SearchStrategy:
    from companion.onboard.config import ServiceConfig

    return _schema_table(ServiceConfig())


def camera_tables() -> st.SearchStrategy:
    from companion.camera.config import CameraWorkerConfig

    return _schema_table(CameraWorkerConfig())
