"""Our filter on the real cam0 frames (a standing vehicle: the vision update must refuse to fuse)."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from companion.analysis.data import paths
from companion.camera.model import CameraModel
from companion.nav.types import TrackFrame

from .data import DATASET, Sequence
from .run import RunResult, run_navigator, validation_config
from .synthesis import synthesize_gps


# -- real frames --------------------------------------------------------------------------------------------
def real_track_frames(data_dir: Path, model: CameraModel) -> list[TrackFrame]:
    """The 40 real cam0 images through the camera worker's tracker, as the navigator's TrackFrames."""
    from companion.camera.sources import DirSource
    from companion.camera.tracker import Tracker

    src = DirSource(data_dir / "cam0")
    tracker = Tracker(model)
    out = []
    for k, frame in enumerate(src.frames(threading.Event())):
        if frame is None:
            continue
        r = tracker.step(frame.image)
        out.append(TrackFrame(frame.time_usec * 1e-6, r.ids, r.uv, model.sigma_px / model.fx_px, 0, k))
    return out


def run_real_frames(seq: Sequence, rng: np.random.Generator, data_dir: Path | None = None) -> RunResult:
    data_dir = data_dir or paths.dataset_dir(DATASET)
    """The real frames (t = 0 … 1.95 s, standing still) into the navigator on the real IMU, with vision on."""
    frames = real_track_frames(data_dir, seq.cam0.model)
    for i, fr in enumerate(frames):  # onto the filter's time base: the frames are stamped on the IMU grid
        k = int(np.argmin(np.abs(seq.imu_t_s - (fr.time_s - seq.t0_unix_s))))
        frames[i] = TrackFrame(float(seq.imu_t_s[k]), fr.ids, fr.uv, fr.sigma_norm, fr.camera_id, fr.seq)
    t_end = frames[-1].time_s + 0.05
    cfg = validation_config(seq, vision=True)
    gps = synthesize_gps(seq, rng, t_end)
    return run_navigator(seq, cfg, gps, frames, t_end, 0.0, "real cam0 frames")
