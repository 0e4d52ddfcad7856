"""What the sequence lacks, synthesized (seeded): GPS from the truth, room landmarks and their cam0 tracks."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.analysis.data import euroc
from companion.nav import earth
from companion.nav.types import GpsFix, TrackFrame
from sitl import geo
from sitl.sensors import CameraModel as SimCameraModel
from sitl.sensors import camera_points
from sitl.trajectory import TruthSamples

from .data import (
    GPS_RATE_HZ,
    GPS_SIGMA_POS_M,
    GPS_SIGMA_VEL_MPS,
    LANDMARK_DENSITY_PER_M2,
    MIN_DEPTH_M,
    PIXEL_SIGMA_PX,
    ROOM_WALL_HEIGHT_M,
    ROOM_X_M,
    ROOM_Y_M,
    Array,
    Sequence,
)


# -- synthesis ------------------------------------------------------------------------------------------
def synthesize_gps(seq: Sequence, rng: np.random.Generator, t_end_s: float | None = None) -> list[GpsFix]:
    """1 Hz fixes at truth epochs: position σ 0.5 m (N, E, D), velocity σ 0.1 m/s (N, E, D)."""
    t_end = float(seq.t_s[-1]) if t_end_s is None else t_end_s
    step = round(float(seq.cam0.rate_hz) / GPS_RATE_HZ)
    idx = np.arange(0, len(seq.t_s), step)
    # Noise for every fix of the recording, drawn fix by fix, so a shortened window sees the same first fixes.
    noise = rng.normal(0.0, 1.0, (len(idx), 6))
    keep = seq.t_s[idx] <= t_end + 1e-9
    idx, noise = idx[keep], noise[keep]
    dp, dv = noise[:, :3] * GPS_SIGMA_POS_M, noise[:, 3:] * GPS_SIGMA_VEL_MPS
    out = []
    for j, i in enumerate(idx):
        lat, lon, alt = earth.displace(float(seq.lat_rad[i]), float(seq.lon_rad[i]), float(seq.alt_m[i]), dp[j])
        out.append(
            GpsFix(
                float(seq.t_s[i]),
                lat,
                lon,
                alt,
                seq.vel_n_mps[i] + dv[j],
                3,
                GPS_SIGMA_POS_M,
                GPS_SIGMA_POS_M,
                GPS_SIGMA_VEL_MPS,
                num_sats=12,
            )
        )
    return out


def room_landmarks(rng: np.random.Generator, density_per_m2: float = LANDMARK_DENSITY_PER_M2) -> Array:
    """Points uniformly on the four walls and the floor of the room box, (M, 3) in the world frame."""
    (x0, x1), (y0, y1), h = ROOM_X_M, ROOM_Y_M, ROOM_WALL_HEIGHT_M
    parts = []

    def n_for(area: float) -> int:
        return round(area * density_per_m2)

    for x in (x0, x1):  # walls at fixed x
        n = n_for((y1 - y0) * h)
        parts.append(np.column_stack([np.full(n, x), rng.uniform(y0, y1, n), rng.uniform(0.0, h, n)]))
    for y in (y0, y1):  # walls at fixed y
        n = n_for((x1 - x0) * h)
        parts.append(np.column_stack([rng.uniform(x0, x1, n), np.full(n, y), rng.uniform(0.0, h, n)]))
    n = n_for((x1 - x0) * (y1 - y0))
    parts.append(np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), np.zeros(n)]))  # floor
    return np.vstack(parts)


def landmarks_ecef(seq: Sequence, landmarks_w: Array) -> Array:
    lat0, lon0, alt0 = seq.origin
    dr = euroc.world_to_ned(landmarks_w)
    n = len(dr)
    lat, lon, alt = geo.displace(np.full(n, lat0), np.full(n, lon0), np.full(n, alt0), dr)
    return geo.geodetic_to_ecef(lat, lon, alt)


def truth_samples(seq: Sequence, idx: NDArray[np.int64]) -> TruthSamples:
    """Truth at the given epochs as the simulator's record (rates and specific force unused here: zeros)."""
    z = np.zeros((len(idx), 3))
    return TruthSamples(
        seq.t_s[idx],
        seq.lat_rad[idx],
        seq.lon_rad[idx],
        seq.alt_m[idx],
        seq.vel_n_mps[idx],
        seq.euler_rad[idx],
        seq.C_b_n[idx],
        z,
        z,
        z,
    )


def sim_camera(seq: Sequence, C_b_c: Array | None = None) -> SimCameraModel:
    """cam0's mounting as the simulator's camera record (only C_b_c and the lever arm are used)."""
    m = seq.cam0.model
    return SimCameraModel(
        rate_hz=seq.cam0.rate_hz,
        width_px=m.width_px,
        height_px=m.height_px,
        C_b_c=seq.cam0.C_b_c if C_b_c is None else C_b_c,
        lever_arm_b_m=tuple(float(x) for x in seq.cam0.lever_arm_b_m),
        pixel_sigma=PIXEL_SIGMA_PX,
        max_range_m=float("inf"),
    )


def project_cam0(seq: Sequence, x_c: Array) -> tuple[NDArray[np.bool_], Array]:
    """Camera-frame points (M, 3) → (visible mask, distorted pixel positions of the visible ones)."""
    m = seq.cam0.model
    front = x_c[:, 2] > MIN_DEPTH_M
    px = np.zeros((0, 2))
    if front.any():
        # Points far off-axis could fold back into the image through the polynomial: keep r below the corner's.
        xy = x_c[front, :2] / x_c[front, 2:3]
        front[np.flatnonzero(front)[np.hypot(xy[:, 0], xy[:, 1]) > 2.0]] = False
    if front.any():
        px, _ = cv2.projectPoints(x_c[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), m.K, m.D)
        px = px.reshape(-1, 2)
    inside = (px[:, 0] >= 0) & (px[:, 0] <= m.width_px - 1) & (px[:, 1] >= 0) & (px[:, 1] <= m.height_px - 1)
    vis = np.zeros(len(x_c), bool)
    vis[np.flatnonzero(front)[inside]] = True
    return vis, px[inside]


@dataclass
class SyntheticTracks:
    frames: list[TrackFrame]
    px: list[Array]  # noisy distorted pixel positions per frame, same order as the frame's ids
    truth_index: NDArray[np.int64]  # truth epoch of each frame
    landmarks_w: Array
    landmarks_ecef: Array


def synthesize_tracks(
    seq: Sequence,
    landmarks_w: Array,
    rng: np.random.Generator,
    t_end_s: float | None = None,
    C_b_c: Array | None = None,
) -> SyntheticTracks:
    """cam0 feature tracks at every truth epoch (20 Hz) up to ``t_end_s``; ``C_b_c`` overrides the true
    mounting (tests use it to show that a wrong extrinsic breaks the heading)."""
    t_end = float(seq.t_s[-1]) if t_end_s is None else t_end_s
    idx = np.flatnonzero(seq.t_s <= t_end + 1e-9).astype(np.int64)
    lm_e = landmarks_ecef(seq, landmarks_w)
    cam = sim_camera(seq, C_b_c)
    model = seq.cam0.model
    sigma_norm = PIXEL_SIGMA_PX / model.fx_px
    states = truth_samples(seq, idx)
    frames, pxs = [], []
    for j, i in enumerate(idx):
        x_c = camera_points(states.at(j), lm_e, cam)
        vis, px = project_cam0(seq, x_c)
        ids = np.flatnonzero(vis).astype(np.int64)
        noisy = px + rng.normal(0.0, PIXEL_SIGMA_PX, px.shape)
        frames.append(TrackFrame(float(seq.t_s[i]), ids, model.undistort(noisy), sigma_norm, 0, int(j)))
        pxs.append(noisy)
    return SyntheticTracks(frames, pxs, idx, landmarks_w, lm_e)
