"""The fleet messages (protobuf, ``companion/proto/fleet.proto``): what each companion publishes for the ground
(``companion/<vehicle>/nav/estimate``, ``companion/<vehicle>/health``), encoded here for the onboard publisher and
decoded here for the ground's viewer. The only place their units are converted."""

from __future__ import annotations

import math
from typing import Any

from companion.adapters.decode import DecodeError, parse_versioned
from companion.proto import fleet_pb2

SCHEMA_VERSION = 1
ESTIMATE_PATTERN = "companion/*/nav/estimate"
HEALTH_PATTERN = "companion/*/health"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # zenohd's port; on the ground, listen on the radio interface instead


NavEstimate = fleet_pb2.NavEstimate
HealthSummary = fleet_pb2.HealthSummary


class FleetDecodeError(DecodeError):
    """A fleet message that must be dropped; ``reason`` is a counter name."""


# -- encoding -------------------------------------------------------------------------------------------------
def estimate_message(
    vehicle: str,
    seq: int,
    est: Any | None,
    *,
    healthy: bool,
    vision_enabled: bool,
    vision_active: bool,
    reset_counter: int = 0,
) -> NavEstimate:
    """A :class:`NavEstimate` from a :class:`companion.nav.navigator.Estimate` (``None``: not initialized)."""
    m = NavEstimate(
        version=SCHEMA_VERSION,
        vehicle=vehicle,
        seq=seq,
        healthy=healthy,
        vision_enabled=vision_enabled,
        vision_active=vision_active,
        reset_counter=reset_counter & 0xFFFFFFFF,
    )
    if est is None:
        return m
    m.initialized = True
    m.time_usec = max(0, round(est.time_s * 1e6))
    m.lat_deg, m.lon_deg, m.alt_m = math.degrees(est.lat_rad), math.degrees(est.lon_rad), float(est.alt_m)
    m.vel_n_mps, m.vel_e_mps, m.vel_d_mps = (float(v) for v in est.vel_n_mps)
    m.roll_rad, m.pitch_rad, m.yaw_rad = (float(v) for v in est.euler_rad)
    m.sd_roll_rad, m.sd_pitch_rad, m.sd_yaw_rad = (float(v) for v in est.sd_euler_rad)
    m.sd_pos_n_m, m.sd_pos_e_m, m.sd_pos_d_m = (float(v) for v in est.sd_pos_n_m)
    m.sd_vel_n_mps, m.sd_vel_e_mps, m.sd_vel_d_mps = (float(v) for v in est.sd_vel_n_mps)
    return m


def _parse(cls, payload: bytes):
    m = parse_versioned(cls, payload, SCHEMA_VERSION, FleetDecodeError)
    if not m.vehicle:
        raise FleetDecodeError("no_vehicle")
    return m


# Every number of an initialized estimate must be finite.
_ESTIMATE_FLOATS = [f.name for f in NavEstimate.DESCRIPTOR.fields if f.type == f.TYPE_DOUBLE]


def decode_estimate(payload: bytes) -> NavEstimate:
    """Bytes → :class:`NavEstimate`, or :class:`FleetDecodeError` (decode, version, no_vehicle, nan, range)."""
    m = _parse(NavEstimate, payload)
    if m.initialized:
        if not all(math.isfinite(getattr(m, k)) for k in _ESTIMATE_FLOATS):
            raise FleetDecodeError("nan")
        if abs(m.lat_deg) > 90.0 or abs(m.lon_deg) > 180.0:
            raise FleetDecodeError("range")
    return m


def decode_health(payload: bytes) -> HealthSummary:
    """Bytes → :class:`HealthSummary`, or :class:`FleetDecodeError` (decode, version, no_vehicle)."""
    return _parse(HealthSummary, payload)

