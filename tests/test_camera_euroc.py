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
        + "; ".join(f"solver 0→{j}: {s.reason}, parallax {s.parallax:.2e} ({s.parallax * 458.654:.2f} px)"
                    for j, s in sols.items())
    )
    assert min(n_tracks) >= 60
    assert survival > 0.8
    # Standing still (truth: 2 mm, ~0.1° of jitter over the 2 s): sub-pixel frame-to-frame motion only.
    assert med_px < 0.5 and med_norm < 1e-3
    for s in sols.values():
        assert not s.ok and s.reason == "low_parallax"
        assert s.parallax < 5 * np.sqrt(2) * sigma_norm  # the flow is below the solver's noise floor
