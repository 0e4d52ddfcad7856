"""Real frames: the first 40 EuRoC V1_01 cam0 images (2 s, the vehicle standing still) through the tracker,
then a 1 s frame pair through the nav core's epipolar solver, which must refuse the zero baseline."""

from __future__ import annotations

import itertools
import threading

import numpy as np

from companion.camera.model import CameraModel
from companion.camera.sources import DirSource
from companion.camera.tracker import Tracker
from companion.nav.epipolar import solve_translation

from .conftest import shared_data

# cam0_sensor.yaml: pinhole intrinsics, radial-tangential distortion, 752x480.
EUROC_CAM0 = CameraModel(
    752, 480, 458.654, 457.296, 367.215, 248.375, "radtan", [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
)


def test_euroc_standstill_tracks_are_stable_and_the_solver_refuses_low_parallax() -> None:

    cam0 = shared_data("euroc_v1_01", "cam0")
    src = DirSource(cam0)
    tracker = Tracker(EUROC_CAM0)
    results, times = [], []
    for frame in src.frames(threading.Event()):
        assert frame is not None
        results.append(tracker.step(frame.image))
        times.append(frame.time_usec)
    assert len(results) == 40 and src.bad == 0
    assert np.all(np.diff(times) > 0) and abs((times[-1] - times[0]) * 1e-6 - 1.95) < 0.01  # 20 Hz from the index

    n_tracks = [len(r.ids) for r in results]
    first = results[0]
    survivors = set(first.ids).intersection(*(set(r.ids) for r in results[1:]))
    survival = len(survivors) / len(first.ids)
    motion_px, motion_norm = [], []
    for a, b in itertools.pairwise(results):
        _, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
        motion_px.append(np.linalg.norm(b.px[ib] - a.px[ia], axis=1))
        motion_norm.append(np.linalg.norm(b.uv[ib] - a.uv[ia], axis=1))
    med_px = float(np.median(np.concatenate(motion_px)))
    med_norm = float(np.median(np.concatenate(motion_norm)))

    # Frames 0 and 19 (0.95 s apart) and 0 and 39 (1.95 s): common tracks to the solver, R_c = I.
    sigma_norm = EUROC_CAM0.sigma_px / EUROC_CAM0.fx_px
    sols = {}
    for j in (19, 39):
        _, ia, ib = np.intersect1d(first.ids, results[j].ids, return_indices=True)
        sols[j] = solve_translation(first.uv[ia], results[j].uv[ib], np.eye(3), sigma_norm, np.random.default_rng(0))
    print(
        f"\nEuRoC V1_01 cam0, 40 frames: tracks/frame min {min(n_tracks)} median {int(np.median(n_tracks))} "
        f"max {max(n_tracks)}; {len(survivors)}/{len(first.ids)} ids of frame 0 survive all 40 ({survival:.0%}); "
        f"median frame-to-frame motion {med_px:.3f} px ({med_norm:.2e} normalized); "
        + "; ".join(
            f"solver 0→{j}: {s.reason}, parallax {s.parallax:.2e} ({s.parallax * 458.654:.2f} px)"
            for j, s in sols.items()
        )
    )
    assert min(n_tracks) >= 60
    assert survival > 0.8
    # Standing still (truth: 2 mm, ~0.1° of jitter over the 2 s): sub-pixel frame-to-frame motion only.
    assert med_px < 0.5 and med_norm < 1e-3
    for s in sols.values():
        assert not s.ok and s.reason == "low_parallax"
        assert s.parallax < 5 * np.sqrt(2) * sigma_norm  # the flow is below the solver's noise floor


def test_euroc_frames_refused_by_the_filters_vision_update() -> None:
    """The same 40 real frames as TrackFrames into the navigator of a vehicle at rest: every vision attempt is
    refused, with its reason (no baseline / no parallax), and nothing is fused."""
    import math

    from companion.nav.config import FilterConfig, VisionConfig
    from companion.nav.navigator import Navigator
    from companion.nav.rotation import euler_to_dcm
    from companion.nav.types import ImuSample, NavState, TrackFrame

    cam0 = shared_data("euroc_v1_01", "cam0")
    src = DirSource(cam0)
    tracker = Tracker(EUROC_CAM0)
    frames = []
    for seq, frame in enumerate(src.frames(threading.Event())):
        r = tracker.step(frame.image)
        frames.append(TrackFrame(frame.time_usec * 1e-6, r.ids, r.uv, EUROC_CAM0.sigma_px / EUROC_CAM0.fx_px, 0, seq))
    t0 = frames[0].time_s
    cfg = FilterConfig(vision=VisionConfig(max_interval_s=0.5))
    nav = Navigator(cfg, initial=NavState(t0, math.radians(47.4), math.radians(8.5), 400.0, np.zeros(3),
                                          euler_to_dcm(0.0, 0.0, 0.3)))  # fmt: skip
    g = np.array([0.0, 0.0, -9.806])
    fi = 0
    for k in range(1, 401):  # 2 s at 200 Hz standing still
        t = t0 + k * 0.005
        nav.imu(ImuSample(t, 0.005, np.zeros(3), g * 0.005))
        while fi < len(frames) and frames[fi].time_s <= t:
            nav.frame(frames[fi])
            fi += 1
    statuses = [s for s in nav.pop_statuses() if s.source == "vision"]
    tried = [s for s in statuses if s.reason not in ("keyframe", "waiting_baseline")]
    assert len(tried) >= 2 and not any(s.fused for s in statuses)
    assert {s.reason for s in tried} <= {"low_baseline", "low_parallax"}, {s.reason for s in tried}
    assert nav.counters["vision.fused"] == 0
