"""The mock autopilot's faults: what each kind is called, how long it lasts by default, when it is active, and the
state each one keeps while it is injected (:class:`FaultState`). The injection itself is the autopilot's."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Fault kinds and their default DURATION [s of sim time] (START defaults to 30 s); see sitl/cli.py for each one.
FAULT_DEFAULT_S = {
    "garbage": 1.0, "crc": 1.0, "absurd_imu": 0.0, "duplicate": 1.0, "reorder": 1.0,
    "gps_outage": 60.0, "gps_jump": 3.0, "imu_gap": 0.5, "imu_rate": 10.0, "reboot": 0.0,
    "link_drop": 5.0, "camera_blackout": 10.0, "zenoh_restart": 5.0,
}  # fmt: skip
FAULT_KINDS = tuple(FAULT_DEFAULT_S)
FAULT_ALIASES = {"gps_nofix": "gps_outage", "time_jump": "reboot"}  # earlier names, still accepted
GPS_JUMP_M = 50.0  # gps_jump: horizontal offset of the reported position (multipath), bearing drawn from the seed
IMU_RATE_FAULT_HZ = 20.0  # imu_rate: the IMU stream falls to this rate, whatever was requested


@dataclass(frozen=True)
class Fault:
    """A fault from ``start_s`` for ``duration_s`` of sim time (default: the kind's, :data:`FAULT_DEFAULT_S`).
    The earlier names ``gps_nofix`` and ``time_jump`` are taken as ``gps_outage`` and ``reboot``."""

    kind: str
    start_s: float = 30.0
    duration_s: float | None = None  # None: the kind's default

    def __post_init__(self) -> None:
        kind = FAULT_ALIASES.get(self.kind, self.kind)
        object.__setattr__(self, "kind", kind)
        if self.duration_s is None:
            object.__setattr__(self, "duration_s", FAULT_DEFAULT_S.get(kind, 1.0))

    @property
    def end_s(self) -> float:
        return self.start_s + float(self.duration_s or 0.0)

    @classmethod
    def parse(cls, text: str) -> Fault:
        """``KIND[:START[:DURATION]]``; raises ValueError with a one-line reason."""
        kind, *rest = text.split(":")
        if kind not in FAULT_KINDS and kind not in FAULT_ALIASES:
            raise ValueError(f"unknown fault {kind!r}; choose from {', '.join(FAULT_KINDS)}")
        try:
            nums = [float(x) for x in rest]
        except ValueError:
            nums = []
        if len(rest) > 2 or len(nums) != len(rest) or any(not (math.isfinite(x) and x >= 0) for x in nums):
            raise ValueError(f"bad fault {text!r}: expected KIND[:START[:DURATION]] with seconds ≥ 0")
        return cls(kind, *nums)

    def active(self, t_s: float) -> bool:
        start_us = round(self.start_s * 1e6)  # in µs like the epochs, so window ends are exact
        return start_us <= round(t_s * 1e6) < start_us + round(float(self.duration_s or 0.0) * 1e6)


class FaultState:
    """One fault while it runs: its random generator, where it is, what it has done."""

    def __init__(self, fault: Fault, rng: np.random.Generator) -> None:
        self.fault, self.rng = fault, rng
        self.tick_us = round(fault.start_s * 1e6)
        self.end_us = round(fault.end_s * 1e6)
        self.count = 0  # frames injected, replaced, doubled, held back or withheld (1 for absurd_imu, reboot, ...)
        self.started = self.ended = False  # edge-triggered kinds (reboot, link_drop, zenoh_restart)
        self.bearing: float | None = None  # gps_jump: direction of the offset [rad from north]
