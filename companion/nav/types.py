"""Typed records that cross the boundary of the navigation core (live, replay and simulation alike)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]


@dataclass(slots=True)  # read-only by convention; not frozen: a frozen __init__ costs 4× and this is per sample
class ImuSample:
    """One IMU interval ending at ``time_s``, as increments over ``dt_s``.

    ``dtheta_b_rad`` = ∫ω_ib^b dt and ``dvel_b_mps`` = ∫f^b dt in body axes. ``from_rates`` marks samples
    made from instantaneous rates (rate × dt, e.g. RAW_IMU), for which coning/sculling is not applied.
    """

    time_s: float
    dt_s: float
    dtheta_b_rad: Vec3
    dvel_b_mps: Vec3
    from_rates: bool = False

    @staticmethod
    def from_rate_sample(time_s: float, dt_s: float, gyro_rps: Vec3, accel_mps2: Vec3) -> ImuSample:
        """Increments from one rate sample taken as the mean over the interval."""
        return ImuSample(time_s, dt_s, np.asarray(gyro_rps, float) * dt_s, np.asarray(accel_mps2, float) * dt_s, True)


@dataclass(frozen=True, slots=True)
class GpsFix:
    """A GPS fix valid at ``time_s`` (antenna position, WGS-84; velocity in NED).

    ``vel_n_mps[2]`` is NaN when the receiver reports no vertical velocity (GPS_RAW_INT has none).
    Accuracies are 1σ as the receiver reports them, or None when it does not.
    """

    time_s: float
    lat_rad: float
    lon_rad: float
    alt_m: float
    vel_n_mps: Vec3
    fix_type: int = 3
    h_acc_m: float | None = None
    v_acc_m: float | None = None
    vel_acc_mps: float | None = None
    num_sats: int = 0

    @property
    def has_vel_d(self) -> bool:
        return bool(np.isfinite(self.vel_n_mps[2]))


@dataclass(frozen=True, slots=True)
class TrackFrame:
    """Feature tracks of one camera frame: ids and undistorted normalized coordinates (u = x/z, v = y/z)."""

    time_s: float
    ids: NDArray[np.int64]
    uv: NDArray[np.float64]  # (N, 2)
    sigma_norm: float  # 1σ of u and v on the normalized image plane (pixel σ / focal length)
    camera_id: int = 0
    seq: int = 0


AidSource = Literal["gps_pos", "gps_vel", "vision"]
AidReason = Literal[
    # fused (after a gate timeout: once the measured states were forgotten, see Navigator)
    "fused",
    "fused_reset",
    # not fused, any source: innovation outside the χ² gate; non-finite innovation or H; too old, or ahead of the IMU
    "gated",
    "invalid",
    "stale",
    "future",
    # vision, the keyframe pairing: this frame became the keyframe (or a clone of the window); the baseline is still
    # growing
    "keyframe",
    "waiting_baseline",
    # vision, refused by the geometry (vision.vision_measurement and epipolar's solutions)
    "too_few_tracks",
    "low_baseline",
    "long_baseline",
    "translation_off_axis",
    "low_parallax",
    "degenerate_geometry",
    "too_few_inliers",
    "ill_conditioned",
    # vision while the heading is unknown: the pair set the heading (Navigator); not used (heading.from_vision off)
    "heading_aligned",
    "heading_unknown",
]
SolutionReason = Literal["ok"] | AidReason  # a geometric solution's verdict (vision, epipolar): "ok" or why not
AID_SOURCES: frozenset[str] = frozenset(get_args(AidSource))
AID_REASONS: frozenset[str] = frozenset(get_args(AidReason))


HeadingSource = Literal["unknown", "from_vision", "from_gsf", "from_prior", "from_course"]
HEADING_SOURCES: tuple[str, ...] = get_args(HeadingSource)  # their order is HEARTBEAT.custom_mode's code


@dataclass(frozen=True, slots=True)
class HeadingState:
    """Where the filter's heading came from and its 1σ now. "unknown": tilt only, the heading a placeholder
    (σ = heading.unknown_sd_rad) until a source gives it; ``since_s`` is when the state last changed."""

    source: HeadingSource
    sd_rad: float
    since_s: float

    @property
    def known(self) -> bool:
        return self.source != "unknown"


class EventLevel(IntEnum):
    """How much a navigator event matters: syslog's levels (RFC 5424), the numbering MAVLink's MAV_SEVERITY uses."""

    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6


class NavEvent(str):
    """A state change of the navigator worth a STATUSTEXT: its text, carrying its :class:`EventLevel`."""

    level: EventLevel

    def __new__(cls, text: str, level: EventLevel = EventLevel.INFO) -> NavEvent:
        event = super().__new__(cls, text)
        event.level = level
        return event


@dataclass(frozen=True, slots=True)
class AidStatus:
    """One record per aid-source measurement considered (PX4 EKF2's EstimatorAidSource): when, the innovation,
    its variance and test ratio, and whether it was fused or why not. Each update of a source writes exactly one."""

    source: AidSource
    time_s: float
    fused: bool
    reason: AidReason  # the counters are "<source>.<reason>"
    innovation: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    innovation_var: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))  # diag of S
    nis: float = float("nan")  # yᵀ S⁻¹ y
    test_ratio: float = float("nan")  # nis / gate; > 1 is rejected
    extra: dict[str, float] = field(default_factory=dict)


@dataclass(slots=True)
class NavState:
    """Nominal (whole-state) navigation solution of the strapdown INS."""

    time_s: float
    lat_rad: float
    lon_rad: float
    alt_m: float
    vel_n_mps: Vec3
    C_b_n: NDArray[np.float64]
    bias_gyro_rps: Vec3 = field(default_factory=lambda: np.zeros(3))
    bias_accel_mps2: Vec3 = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> NavState:
        return NavState(
            self.time_s,
            self.lat_rad,
            self.lon_rad,
            self.alt_m,
            self.vel_n_mps.copy(),
            self.C_b_n.copy(),
            self.bias_gyro_rps.copy(),
            self.bias_accel_mps2.copy(),
        )
