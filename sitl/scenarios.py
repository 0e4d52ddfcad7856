"""Named scenarios (trajectory + sensor models, docs/design.md §4 values) and a one-call simulation of all sensors."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.nav.earth import G0_MPS2
from companion.nav.types import GpsFix, ImuSample, TrackFrame

from .sensors import (
    CameraModel,
    CameraSim,
    GpsModel,
    GpsSim,
    ImuErrorModel,
    ImuSim,
    imu_model_fields,
    make_landmark_field,
    make_landmarks,
)
from .trajectory import MULTIROTOR, AnyTrajectory, Truth, make_trajectory

MG_MPS2 = G0_MPS2 / 1000.0
# Generator index per sensor: SeedSequence([seed, index]) keeps each stream independent of the others' use.
_IMU, _GPS, _CAMERA, _LANDMARKS = range(4)


@dataclass
class LandmarkModel:
    """Layout of the two landmark walls flanking the path (the paper's Fig. 5), see :func:`make_landmarks`."""

    lateral_offset_m: float = 10.0
    spacing_m: float = 12.0
    heights_agl_m: tuple[float, ...] = tuple(range(20, 81, 6))
    ahead_m: float = 200.0


@dataclass
class LandmarkField:
    """Landmark columns on a grid over the flight area (multirotor flights), see :func:`make_landmark_field`."""

    spacing_m: float = 25.0
    heights_agl_m: tuple[float, ...] = tuple(range(2, 63, 6))
    margin_m: float = 150.0
    clearance_m: float = 8.0


# The battery swap: the autopilot is off for 30 s on the ground (no IMU, GPS or HEARTBEAT), then boots again.
BATTERY_SWAP_FAULT = "reboot:60:30"


@dataclass
class Scenario:
    name: str
    trajectory: AnyTrajectory
    imu: ImuErrorModel
    gps: GpsModel
    camera: CameraModel
    landmarks: LandmarkModel | LandmarkField = dataclasses.field(default_factory=LandmarkModel)
    # Faults that belong to the flight (``KIND:START:DURATION`` as ``companion-sitl --fault``), always injected.
    faults: tuple[str, ...] = ()


def make_scenario(name: str, **overrides: Any) -> Scenario:
    """Scenario for one of the named trajectories with the paper's sensors.

    Multirotor flights (:data:`sitl.trajectory.MULTIROTOR`) get a landmark field instead of the two walls, and
    "battery_swap" its autopilot reboot (:data:`BATTERY_SWAP_FAULT`). ``overrides``: ``duration_s``, or a field
    of :class:`Scenario` given either as a whole object or as a dict of field changes, e.g.
    ``make_scenario("turn", imu={"rate_hz": 400.0})``. In "paper" the IMU biases are the paper's deterministic
    +0.001 rad/s and +1 mg on every axis; elsewhere they are drawn. ``imu_profile``: fly that IMU profile of
    companion/nav/imu_profiles.py instead of the paper's IMU (noise, bias random walks, biases drawn with its
    initial σ, also in "paper"), so the flight matches what a filter with that profile assumes.
    """
    imu_profile = overrides.pop("imu_profile", None)
    fixed = {"gyro_bias_rps": (1e-3,) * 3, "accel_bias_mps2": (MG_MPS2,) * 3} if name == "paper" else {}
    imu: dict[str, Any] = {"gyro_noise_rps": 0.01, "accel_noise_mps2": 0.1 * MG_MPS2, **fixed}
    if imu_profile is not None:
        imu_over = overrides.get("imu")
        rate = float(imu_over.get("rate_hz", 100.0)) if isinstance(imu_over, dict) else 100.0
        imu = imu_model_fields(imu_profile, rate)  # per-sample σ at the rate it will run
    sc = Scenario(
        name,
        make_trajectory(name, overrides.pop("duration_s", None)),
        ImuErrorModel(rate_hz=100.0, **imu),
        GpsModel(rate_hz=1.0, sigma_ne_m=3.7, sigma_d_m=1.0, sigma_vel_mps=0.1),
        CameraModel(rate_hz=10.0, width_px=640, height_px=480, hfov_deg=40.0, pixel_sigma=2.0, max_range_m=150.0),
    )
    if name in MULTIROTOR:
        sc.landmarks = LandmarkField()
        sc.faults = (BATTERY_SWAP_FAULT,) if name == "battery_swap" else ()
    for key, value in overrides.items():
        if key not in {f.name for f in dataclasses.fields(Scenario)} - {"name"}:
            raise TypeError(f"unknown scenario override {key!r}")
        current = getattr(sc, key)
        setattr(sc, key, dataclasses.replace(current, **value) if isinstance(value, dict) else value)
    return sc


@dataclass
class SimRun:
    truth: Truth
    imu: list[ImuSample]
    gps: list[tuple[float, GpsFix]]  # (arrival time, fix)
    frames: list[TrackFrame]
    landmarks_ecef: NDArray[np.float64]
    imu_sim: ImuSim  # holds the biases actually used

    IMU, GPS, FRAME = 0, 1, 2

    def events(self) -> list[tuple[float, int, ImuSample | GpsFix | TrackFrame]]:
        """All samples in arrival order as (time, kind, sample); at equal times the IMU comes first, so a
        measurement meets a filter that has reached its time."""
        ev: list[tuple[float, int, ImuSample | GpsFix | TrackFrame]] = [(s.time_s, self.IMU, s) for s in self.imu]
        ev += [(arrival, self.GPS, fix) for arrival, fix in self.gps]
        ev += [(f.time_s, self.FRAME, f) for f in self.frames]
        ev.sort(key=lambda e: (e[0], e[1]))
        return ev


def simulate(scenario: Scenario, seed: int, camera: bool = True, t_end_s: float | None = None) -> SimRun:
    """All sensor outputs over [0, t_end] (default: the whole trajectory); the same seed gives the same run."""
    truth = Truth(scenario.trajectory)
    t_end = scenario.trajectory.duration_s if t_end_s is None else float(t_end_s)
    rng = [np.random.default_rng(np.random.SeedSequence([seed, i])) for i in (_IMU, _GPS)]
    imu_sim = ImuSim(scenario.imu, rng[_IMU])
    imu = imu_sim.samples(truth, 0.0, t_end)
    gps = GpsSim(scenario.gps, rng[_GPS]).fixes(truth, 0.0, t_end)
    landmarks, frames = np.zeros((0, 3)), []
    if camera:
        landmarks, cam_rng = camera_world(scenario, seed, truth)
        frames = CameraSim(scenario.camera, landmarks, cam_rng).frames(truth, 0.0, t_end)
    return SimRun(truth, imu, gps, frames, landmarks, imu_sim)


def camera_world(scenario: Scenario, seed: int, truth: Truth) -> tuple[NDArray[np.float64], np.random.Generator]:
    """The landmarks (M, 3) ECEF and the camera's noise generator, drawn exactly as :func:`simulate` draws them,
    so a live camera stream (``sitl.camera_stream``) sees the same world and the same pixel noise."""
    gen = [np.random.default_rng(np.random.SeedSequence([seed, i])) for i in (_CAMERA, _LANDMARKS)]
    lm = scenario.landmarks
    make = make_landmark_field if isinstance(lm, LandmarkField) else make_landmarks
    landmarks = make(truth, gen[1], **dataclasses.asdict(lm))
    return landmarks, gen[0]


def sensor_streams(
    scenario: Scenario, seed: int, t_end_s: float | None = None
) -> tuple[Truth, ImuSim, Iterator[ImuSample], list[tuple[float, GpsFix]]]:
    """:func:`simulate` without the camera for live streaming: the IMU samples as a lazy iterator (the same
    values, generators and chunking as ``simulate``), so a long flight never holds all its samples at once."""
    truth = Truth(scenario.trajectory)
    t_end = scenario.trajectory.duration_s if t_end_s is None else float(t_end_s)
    imu_sim = ImuSim(scenario.imu, np.random.default_rng(np.random.SeedSequence([seed, _IMU])))
    gps = GpsSim(scenario.gps, np.random.default_rng(np.random.SeedSequence([seed, _GPS]))).fixes(truth, 0.0, t_end)
    return truth, imu_sim, imu_sim.iter_samples(truth, 0.0, t_end), gps
