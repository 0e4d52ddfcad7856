"""What a recording holds: its topics, their schemas, and the messages written on each (built here, written by
``recording.Recorder``); and :func:`recorded_outputs`, which reads the outputs back.

Inputs are ``companion.v1.RawFrame`` (bytes as received, a global sequence number, the host receive time the
service's decisions used) on ``/mavlink/in``, ``/tracks/in`` and ``/control/in``; outputs the same on
``/mavlink/out``. Beside them, for viewing: the MAVLink decoded (one JSON-schema channel per type), the aid
sources' status records (``/aid/<source>``), health snapshots, log lines, and the estimate in Foxglove's
well-known schemas (LocationFix, PoseInFrame, FrameTransform enu → ned → base_link) and on ``/estimate`` with its
σ.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from pathlib import Path

from foxglove import Schema
from foxglove.messages import FrameTransform, LocationFix, LogLevel, Pose, PoseInFrame, Quaternion, Timestamp, Vector3
from google.protobuf import descriptor_pb2

from companion.adapters.mavlink_dialect import mavlink
from companion.nav.rotation import dcm_to_quat
from companion.proto import recording_pb2, tracks_pb2

TOPIC_MAVLINK_IN = "/mavlink/in"
TOPIC_TRACKS_IN = "/tracks/in"
TOPIC_MAVLINK_OUT = "/mavlink/out"
# Accepted parameter changes and commands (RawFrame, link "control", data: one JSON object): what the ground
# station decided to do to the navigator, in the same sequence as the other inputs, so that replay repeats it.
TOPIC_CONTROL_IN = "/control/in"
TOPIC_TF = "/tf"  # foxglove.FrameTransform: "enu" → "ned" (the origin) → "base_link" (the body, FRD)
# Decoded MAVLink beside the raw frames, one JSON-schema channel per message type: /mavlink/in/RAW_IMU, ...
TOPIC_MAVLINK_DECODED = {"in": TOPIC_MAVLINK_IN, "out": TOPIC_MAVLINK_OUT}
def _fds(file_descriptor) -> bytes:
    fds = descriptor_pb2.FileDescriptorSet()
    file_descriptor.CopyToProto(fds.file.add())
    return fds.SerializeToString()


RAW_SCHEMA = Schema(name="companion.v1.RawFrame", encoding="protobuf", data=_fds(recording_pb2.DESCRIPTOR))
TRACKS_SCHEMA = Schema(name="companion.v1.FeatureTracks", encoding="protobuf", data=_fds(tracks_pb2.DESCRIPTOR))
STATUS_SCHEMA = {
    "type": "object",
    "title": "companion.AidStatus",
    "properties": {
        "source": {"type": "string"},
        "time_s": {"type": "number", "description": "sensor time of the measurement [s]"},
        "fused": {"type": "boolean"},
        "reason": {"type": "string"},
        "innovation": {"type": "array", "items": {"type": "number"}},
        "innovation_var": {"type": "array", "items": {"type": "number"}},
        "nis": {"type": "number"},
        "test_ratio": {"type": "number"},
    },
}
HEALTH_SCHEMA = {"type": "object", "title": "companion.Health"}
TOPIC_ESTIMATE = "/estimate"
_NUM = {"type": "number"}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
ESTIMATE_SCHEMA = {
    "type": "object",
    "title": "companion.Estimate",
    "description": "the estimate and its 1σ at the estimate rate; angles in degrees, vectors north, east, down",
    "properties": {
        "time_s": {"type": "number", "description": "sensor time [s]"},
        "lat_deg": _NUM, "lon_deg": _NUM, "alt_m": _NUM,
        "roll_deg": _NUM, "pitch_deg": _NUM, "yaw_deg": _NUM,
        "sd_roll_deg": _NUM, "sd_pitch_deg": _NUM, "sd_yaw_deg": {"type": "number", "description": "heading 1σ [deg]"},
        "vel_ned_mps": _VEC3, "sd_vel_ned_mps": _VEC3, "pos_ned_m": _VEC3, "sd_pos_ned_m": _VEC3,
        "bias_gyro_dps": _VEC3, "sd_bias_gyro_dps": _VEC3, "bias_accel_mps2": _VEC3, "sd_bias_accel_mps2": _VEC3,
        "reset_counter": {"type": "integer"},
    },
}  # fmt: skip
# Foxglove's 3D panel takes its world as ENU (x east, y north, z up): "enu" is the root of /tf, "ned" its child (a
# half turn about the north-east diagonal), so the panel can show the vehicle in either frame.
ENU_TO_NED = Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0, w=0.0)


def _fin(x: float) -> float | None:
    return float(x) if x == x and abs(x) != float("inf") else None


def status_record(s) -> dict:
    """One aid-source status record (``nav.types.AidStatus``) as the ``/aid/<source>`` JSON (STATUS_SCHEMA)."""
    return {
        "source": s.source,
        "time_s": s.time_s,
        "fused": s.fused,
        "reason": s.reason,
        "innovation": [_fin(v) for v in s.innovation.tolist()],
        "innovation_var": [_fin(v) for v in s.innovation_var.tolist()],
        "nis": _fin(s.nis),
        "test_ratio": _fin(s.test_ratio),
    }


def sensor_timestamp(t_s: float) -> Timestamp:
    return Timestamp(int(t_s), round((t_s % 1.0) * 1e9) % 1_000_000_000)


def location_fix(ts: Timestamp, est) -> LocationFix:
    sp = est.sd_pos_n_m**2
    return LocationFix(
        timestamp=ts,
        frame_id="wgs84",
        latitude=math.degrees(est.lat_rad),
        longitude=math.degrees(est.lon_rad),
        altitude=est.alt_m,
        position_covariance=[sp[1], 0, 0, 0, sp[0], 0, 0, 0, sp[2]],  # ENU order
    )


def pose_messages(ts: Timestamp, est, ned) -> tuple[PoseInFrame, list[FrameTransform]]:
    """The pose in the ``ned`` frame and the transforms enu → ned → base_link, at the NED position ``ned``."""
    w, x, y, z = dcm_to_quat(est.C_b_n).tolist()
    position = Vector3(x=ned[0], y=ned[1], z=ned[2])
    pose = PoseInFrame(timestamp=ts, frame_id="ned",
                       pose=Pose(position=position, orientation=Quaternion(x=x, y=y, z=z, w=w)))  # fmt: skip
    tfs = [
        FrameTransform(timestamp=ts, parent_frame_id="enu", child_frame_id="ned",
                       translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=ENU_TO_NED),
        FrameTransform(timestamp=ts, parent_frame_id="ned", child_frame_id="base_link",
                       translation=Vector3(x=ned[0], y=ned[1], z=ned[2]), rotation=Quaternion(x=x, y=y, z=z, w=w)),
    ]  # fmt: skip
    return pose, tfs


def estimate_json(t_s: float, est, ned) -> dict:
    """The estimate and its 1σ as the ``/estimate`` JSON (ESTIMATE_SCHEMA)."""

    def vec(v, scale: float = 1.0) -> list[float | None]:
        return [float(x) * scale if math.isfinite(x) else None for x in v]

    deg = math.degrees(1.0)
    r, p, y = (math.degrees(float(a)) for a in est.euler_rad)
    sr, sp, sy = (math.degrees(float(a)) for a in est.sd_euler_rad)
    return {
        "time_s": t_s, "lat_deg": math.degrees(est.lat_rad), "lon_deg": math.degrees(est.lon_rad),
        "alt_m": est.alt_m, "roll_deg": r, "pitch_deg": p, "yaw_deg": y,
        "sd_roll_deg": sr, "sd_pitch_deg": sp, "sd_yaw_deg": sy,
        "vel_ned_mps": vec(est.vel_n_mps), "sd_vel_ned_mps": vec(est.sd_vel_n_mps),
        "pos_ned_m": None if ned is None else vec(ned), "sd_pos_ned_m": vec(est.sd_pos_n_m),
        "bias_gyro_dps": vec(est.bias_gyro_rps, deg), "sd_bias_gyro_dps": vec(est.sd_bias_gyro_rps, deg),
        "bias_accel_mps2": vec(est.bias_accel_mps2), "sd_bias_accel_mps2": vec(est.sd_bias_accel_mps2),
        "reset_counter": int(est.reset_counter),
    }  # fmt: skip


def log_level(level: int) -> LogLevel:
    """A ``logging`` level as Foxglove's Log level."""
    if level >= logging.ERROR:
        return LogLevel.Error
    return LogLevel.Warning if level >= logging.WARNING else LogLevel.Info


def recorded_outputs(
    path: Path, types: tuple[str, ...] = ("ATTITUDE", "VISION_POSITION_ESTIMATE")
) -> Iterator[tuple[str, tuple]]:
    """Every MAVLink message of ``types`` that the service sent (TOPIC_MAVLINK_OUT) in file order, as (type, field
    values): what a replay of the recording must reproduce bit for bit. Streamed: an hour is 300,000 of them."""
    from mcap.reader import make_reader

    parser = mavlink.MAVLink(None)
    with Path(path).open("rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=[TOPIC_MAVLINK_OUT], log_time_order=False):
            for msg in parser.parse_buffer(recording_pb2.RawFrame.FromString(m.data).data) or []:
                if msg.get_type() in types:
                    d = msg.to_dict()
                    d.pop("mavpackettype")
                    yield msg.get_type(), tuple(tuple(v) if isinstance(v, list) else v for v in d.values())
