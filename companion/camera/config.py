"""Camera worker configuration (``config/camera.toml``): TOML onto dataclasses, validated like the service's."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.adapters.zenoh_io import DEFAULT_ENDPOINT, ZenohConfig
from companion.nav.rotation import C_B_C_NOSE
from companion.onboard.tomlconf import ConfigError, apply_table, read_toml

from .model import DISTORTION_MODELS, CameraModel
from .tracker import TrackerConfig

DEFAULT_TIME_OFFSET_FILE = "/run/companion/time_offset.json"


@dataclass
class MountConfig:
    """Camera mounting, for reference: the service uses its own copy ([filter.vision] in companion.toml)."""

    C_b_c: np.ndarray = field(default_factory=lambda: C_B_C_NOSE.copy())
    lever_arm_b_m: tuple[float, float, float] = (0.3, 0.0, 0.0)


@dataclass
class ZenohSection:
    mode: str = "peer"
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    listen: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    # Zenoh's shared-memory transport, on a link only when its peer enables it too: the simulator's images come
    # through it; the service keeps it off, so tracks go to it over TCP (companion/adapters/zenoh_io.py)
    shared_memory: bool = True

    def session_config(self) -> ZenohConfig:
        return ZenohConfig(
            self.mode, list(self.listen), list(self.connect), self.multicast_scouting, shared_memory=self.shared_memory
        )


@dataclass
class CameraWorkerConfig:
    vehicle: str = "uav1"
    source: str = "v4l2:/dev/video0"  # a real camera: what an installed worker on a board reads
    fps: float = 0.0  # pacing of dir/file sources [frames/s]; 0: as fast as the tracker goes
    sim_queue_size: int = 2  # simulator frames waiting for the tracker; beyond that the oldest is dropped
    time_offset_file: str = DEFAULT_TIME_OFFSET_FILE
    time_offset_max_age_s: float = 10.0
    capture_delay_s: float = 0.0  # live cameras: exposure-to-read latency subtracted before mapping [s]
    status_interval_s: float = 5.0
    frame_timeout_s: float = 2.0  # no frame from the source for this long: STATUS says stalled (still WATCHDOG=1) [s]
    wait_subscriber_s: float = 0.0  # wait this long for a tracks subscriber before the first frame [s]
    camera: CameraModel = field(default_factory=CameraModel)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    mount: MountConfig = field(default_factory=MountConfig)
    zenoh: ZenohSection = field(default_factory=ZenohSection)


def validate(cfg: CameraWorkerConfig) -> None:
    """Range and consistency checks; raises :class:`ConfigError` naming the key."""
    if not cfg.vehicle or any(ch in cfg.vehicle for ch in "/*$?# "):
        raise ConfigError(f"'vehicle' must be a plain name (no / * $ ? # or spaces), got {cfg.vehicle!r}")
    if not cfg.source:
        raise ConfigError("'source' must not be empty")
    non_negative = {"fps": cfg.fps, "capture_delay_s": cfg.capture_delay_s, "wait_subscriber_s": cfg.wait_subscriber_s}
    positive = {
        "time_offset_max_age_s": cfg.time_offset_max_age_s,
        "status_interval_s": cfg.status_interval_s,
        "frame_timeout_s": cfg.frame_timeout_s,
        "camera.fx_px": cfg.camera.fx_px,
        "camera.fy_px": cfg.camera.fy_px,
        "camera.sigma_px": cfg.camera.sigma_px,
        "tracker.min_distance_px": cfg.tracker.min_distance_px,
        "tracker.quality_level": cfg.tracker.quality_level,
        "tracker.lk_epsilon_px": cfg.tracker.lk_epsilon_px,
        "tracker.fb_max_px": cfg.tracker.fb_max_px,
        "tracker.redetect_fraction": cfg.tracker.redetect_fraction,
    }
    for k, v in non_negative.items():
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{k!r} must be zero or positive (got {v})")
    for k, v in positive.items():
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{k!r} must be positive (got {v})")
    at_least = {
        "sim_queue_size": (cfg.sim_queue_size, 1),
        "camera.width_px": (cfg.camera.width_px, 16),
        "camera.height_px": (cfg.camera.height_px, 16),
        "camera.camera_id": (cfg.camera.camera_id, 0),
        "tracker.max_tracks": (cfg.tracker.max_tracks, 1),
        "tracker.grid_cols": (cfg.tracker.grid_cols, 1),
        "tracker.grid_rows": (cfg.tracker.grid_rows, 1),
        "tracker.block_size_px": (cfg.tracker.block_size_px, 3),
        "tracker.border_px": (cfg.tracker.border_px, 0),
        "tracker.lk_window_px": (cfg.tracker.lk_window_px, 5),
        "tracker.lk_levels": (cfg.tracker.lk_levels, 0),
        "tracker.lk_iterations": (cfg.tracker.lk_iterations, 1),
    }
    for k, (v, lo) in at_least.items():
        if v < lo:
            raise ConfigError(f"{k!r} must be at least {lo} (got {v})")
    cam = cfg.camera
    if not (0 <= cam.cx_px <= cam.width_px and 0 <= cam.cy_px <= cam.height_px):
        raise ConfigError(f"'camera.cx_px', 'camera.cy_px' must lie inside the {cam.width_px}x{cam.height_px} image")
    if cam.distortion not in DISTORTION_MODELS:
        raise ConfigError(f"'camera.distortion' must be one of {', '.join(DISTORTION_MODELS)} (got {cam.distortion!r})")
    coeffs = cam.distortion_coeffs
    if not all(math.isfinite(c) for c in coeffs):
        raise ConfigError(f"'camera.distortion_coeffs' must be finite numbers (got {list(coeffs)})")
    counts = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}[cam.distortion]
    if len(coeffs) not in counts and not (cam.distortion == "none" and not any(coeffs)):
        want = " or ".join(map(str, counts))
        raise ConfigError(f"'camera.distortion_coeffs' must have {want} entries for {cam.distortion!r}")
    if not 0 <= cam.camera_id < 2**32:
        raise ConfigError("'camera.camera_id' must fit in 32 bits")
    if cfg.tracker.redetect_fraction > 1 or cfg.tracker.quality_level >= 1:
        raise ConfigError("'tracker.redetect_fraction' must be ≤ 1 and 'tracker.quality_level' < 1")
    if 2 * cfg.tracker.border_px >= min(cam.width_px, cam.height_px):
        raise ConfigError("'tracker.border_px' leaves no image to track in")
    if not all(math.isfinite(x) for x in cfg.mount.lever_arm_b_m):
        raise ConfigError(f"'mount.lever_arm_b_m' must be finite numbers (got {list(cfg.mount.lever_arm_b_m)})")
    C = cfg.mount.C_b_c
    if not (np.allclose(C @ C.T, np.eye(3), atol=1e-6) and np.linalg.det(C) > 0):
        raise ConfigError("'mount.C_b_c' must be a rotation matrix (orthonormal, determinant +1)")
    z = cfg.zenoh
    if z.mode not in ("peer", "client"):
        raise ConfigError(f"'zenoh.mode' must be peer or client (got {z.mode!r})")
    for k, eps in (("zenoh.connect", z.connect), ("zenoh.listen", z.listen)):
        for ep in eps:
            if not re.fullmatch(r"[a-z0-9-]+/[^/\s].*", ep):
                raise ConfigError(f"{k!r}: endpoint {ep!r} must be <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if not z.connect and not z.listen:
        raise ConfigError("'zenoh.connect' and 'zenoh.listen' are both empty: the worker would reach nobody")


def load_camera_config(path: Path | None) -> CameraWorkerConfig:
    """Defaults (the simulator's camera), overlaid with the TOML file when given. Raises :class:`ConfigError`."""
    cfg = CameraWorkerConfig()
    if path is not None:
        apply_table(cfg, read_toml(path), "")
    validate(cfg)
    return cfg
