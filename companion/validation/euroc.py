"""`companion validate euroc`: vision-aided INS on the real IMU of EuRoC MAV "Vicon Room 1 01".

The IMU is the real ADIS16448 stream (200 Hz, as recorded: its gyro z bias of about 0.077 rad/s included);
the GPS and the feature tracks are synthesized from the Vicon truth, seeded, as documented here. Our filter runs
with and without vision, pyins runs as a peer on the same GPS, and everything is scored against the truth.

Frames and origin
    World: Vicon, gravity-aligned, z up. It is mapped to local NED by :func:`companion.data.euroc.world_to_ned`
    (north = world y, east = world x, down = −world z; the world's yaw origin is arbitrary, so this is a choice)
    with the world origin placed at the geodetic origin :data:`ORIGIN_LAT_DEG`, :data:`ORIGIN_LON_DEG`,
    :data:`ORIGIN_ALT_M` (47.3764° N, 8.5481° E, 450 m ellipsoidal: Zurich, where the data was recorded; at
    room scale any origin gives the same numbers up to the Earth rate, whose direction the arbitrary yaw
    origin makes wrong by at most 1.5e-4 rad/s, a thousandth of the gyro bias the filter estimates).
    Body: ``body.yaml`` gives no body extrinsics and ``imu0_sensor.yaml``'s T_BS is the identity, so the body
    is the IMU frame S. S has x up, y right and z along the camera's optical axis; our filter wants FRD, so
    the body frame b is S relabelled: b_x = S_z, b_y = S_y, b_z = −S_x (:data:`C_S_B`, a fixed rotation, no
    physical change). On the ground b is pitched about 22° nose down (the camera looks down).
    Camera: ``cam0_sensor.yaml``'s T_BS maps cam0 vectors and points into S (camera-to-IMU), so
    C_b_c = (C_S_B · R_BS)ᵀ and the camera's lever arm is C_S_B · t_BS (6.8 cm, mostly to the left).

Synthesized GPS (:func:`synthesize_gps`)
    1 Hz at truth epochs t = 0, 1, 2, … s; antenna at the IMU (no lever arm). Position: truth + N(0, 0.5 m)
    on north, east and down. Velocity: GpsFix requires a horizontal velocity (ArduPilot and PX4 receivers
    report one), so it is the truth velocity + N(0, :data:`GPS_SIGMA_VEL_MPS` = 0.05 m/s) on each NED axis
    (a u-blox M8/M9-class speed accuracy), with vertical velocity; accuracies are reported as 0.5 m and
    0.05 m/s. The noise of every fix of the recording is drawn fix by fix, so a shortened window sees the same
    first fixes. pyins gets the same fixes, position only (a position-aided peer) and, as a second
    peer row, position and velocity.

Synthesized feature tracks (:func:`room_landmarks`, :func:`synthesize_tracks`)
    Landmarks uniformly at random (seeded, 5 per m²) on the four walls (0–3.5 m high) and the floor of a box
    x ∈ [−4, 4] m, y ∈ [−4, 5] m (world): the truth stays within x ∈ [−2.2, 2.2], y ∈ [−2.5, 3.4],
    z ∈ [0.9, 1.9], so walls are 1.5–2 m beyond the flown extent (Vicon Room 1 is about 8 m across). The box is
    convex, so no landmark hides another. At every truth epoch (20 Hz, the camera rate) each landmark is taken
    into cam0 with the truth pose and the extrinsics (:func:`sitl.sensors.camera_points`, the simulator's own
    transform), projected with cam0's pinhole intrinsics and radial-tangential distortion
    (``cv2.projectPoints``), kept if in front (z > 0.2 m) and inside the 752×480 image, perturbed by 2 px
    (1σ, independent per axis) in the distorted image, and undistorted to normalized coordinates with the
    camera worker's own :meth:`companion.camera.model.CameraModel.undistort`. Track id = landmark index.
    σ on the normalized plane is published as 2 px / f_x, as the camera worker does (the undistortion
    stretches the noise by 1.25× at the median track and up to 1.5× at the corners; see ``sigma_scale`` below).

Filter configuration (:func:`validation_config`)
    FilterConfig's defaults are the paper's airframe: gyro bias σ 1 mrad/s and accelerometer bias σ 1 mg. The
    real gyro z bias (0.077 rad/s) is 77σ of that and the accelerometer biases (up to 0.15 m/s² in the
    dataset's reference) 15σ, so this dataset uses its own configuration:
    - bias priors :data:`GYRO_BIAS_SIGMA_RPS` = 0.05 rad/s and :data:`ACCEL_BIAS_SIGMA_MPS2` = 0.2 m/s²;
    - the IMU noise densities of ``imu0_sensor.yaml`` ×:data:`IMU_NOISE_INFLATION` = 3 and the bias walks
      ×:data:`BIAS_RW_INFLATION` = 3: in flight, 50 ms increments of this IMU differ from the Vicon truth by
      2.0–2.8× the datasheet accelerometer density and 2× the gyro density (the hexacopter's vibration);
    - GPS σ as synthesized;
    - vision with cam0's extrinsics (C_b_c, lever arm), room-scale baselines (a keyframe pair is fused 1 s
      apart and refused below :data:`VISION_MIN_BASELINE_M` = 0.15 m) and ``sigma_scale`` =
      :data:`VISION_SIGMA_SCALE` = 2: with the truth poses, the 5-DOF measurement's NIS on these tracks
      averages 11.8 at the published σ (5 expected: the undistortion stretch, and the errors-in-variables bias
      of the 2-point start at room depths) and 4.5 at 2σ. The joint 5-DOF solve (``estimate_rotation``, the
      default) is kept: its rotation part calibrates the 0.077 rad/s gyro bias within seconds.

Initial state (:func:`initial_state`), the same for every filter
    At t = 0 (the vehicle stands still): position from the first GPS fix (σ 0.5 m), velocity zero (σ 0.1 m/s),
    roll and pitch levelled on the mean specific force of the first 0.5 s (σ 1°), heading = truth heading +
    :data:`INITIAL_YAW_ERROR_DEG` (σ 0.2 rad), biases zero. Monte Carlo runs (``--runs``) draw the heading
    error from its σ instead, and use new GPS, landmarks and pixel noise.

Consistency
    Heading NEES (err/σ)² per epoch (1 DOF); over M Monte Carlo runs its average at each epoch, the ANEES, has
    the 95% bounds χ²_M(0.025, 0.975)/M, and the figure reported is the time average over t ≥ 20 s with the
    fraction of epochs inside the bounds. A single run reports its mean NEES over t ≥ 20 s and the fraction of
    epochs below χ²_1(0.95) = 3.84 (95% expected).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from companion.camera.model import CameraModel
from companion.data import euroc, paths
from companion.nav import earth
from companion.nav import state as st
from companion.nav.config import FilterConfig, GpsConfig, ImuNoiseConfig, InitialSigmaConfig, VisionConfig
from companion.nav.metrics import anees_bounds, rms
from companion.nav.navigator import Navigator
from companion.nav.rotation import dcm_to_euler, euler_to_dcm, quat_to_dcm, wrap_pi
from companion.nav.types import AidStatus, GpsFix, ImuSample, NavState, TrackFrame
from companion.outdir import make_out_dir
from sitl import geo
from sitl.sensors import CameraModel as SimCameraModel
from sitl.sensors import camera_points
from sitl.trajectory import TruthSamples

Array = NDArray[np.float64]

DATASET = "euroc_v1_01"  # found through companion.data.paths (COMPANION_DATA, ../shared/data, the fetch cache)

ORIGIN_LAT_DEG = 47.3764
ORIGIN_LON_DEG = 8.5481
ORIGIN_ALT_M = 450.0

#: IMU frame S → body FRD: v_b = C_S_B @ v_s (b_x = S_z, b_y = S_y, b_z = −S_x).
C_S_B = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])

GPS_RATE_HZ = 1.0
GPS_SIGMA_POS_M = 0.5
GPS_SIGMA_VEL_MPS = 0.05
PIXEL_SIGMA_PX = 2.0
MIN_DEPTH_M = 0.2
ROOM_X_M = (-4.0, 4.0)  # world x
ROOM_Y_M = (-4.0, 5.0)  # world y
ROOM_WALL_HEIGHT_M = 3.5
LANDMARK_DENSITY_PER_M2 = 5.0

INITIAL_YAW_ERROR_DEG = 10.0
INITIAL_YAW_SIGMA_RAD = 0.2
INITIAL_LEVEL_SIGMA_RAD = math.radians(1.0)
LEVEL_WINDOW_S = 0.5
IMU_NOISE_INFLATION = 3.0
BIAS_RW_INFLATION = 3.0
GYRO_BIAS_SIGMA_RPS = 0.05
ACCEL_BIAS_SIGMA_MPS2 = 0.2
VISION_MIN_BASELINE_M = 0.15
VISION_INTERVAL_S = 1.0
VISION_SIGMA_SCALE = 2.0

SCORE_AFTER_S = 20.0
HEADING_RMS_BAR_DEG = 2.0
CHI2_1_95 = float(chi2.ppf(0.95, 1))


# -- data ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Cam0:
    """cam0 from ``cam0_sensor.yaml``: intrinsics and distortion, and its pose in the body frame."""

    model: CameraModel
    rate_hz: float
    R_BS: Array  # camera → IMU S (rotation of T_BS)
    t_BS_m: Array  # camera origin in S [m]

    @property
    def C_b_c(self) -> Array:
        """Body → camera: v_c = C_b_c @ v_b."""
        return (C_S_B @ self.R_BS).T

    @property
    def lever_arm_b_m(self) -> Array:
        return C_S_B @ self.t_BS_m


def load_cam0(path: Path) -> Cam0:
    """Parse ``cam0_sensor.yaml`` (OpenCV's ``%YAML:1.0`` dialect, read with ``cv2.FileStorage``)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise FileNotFoundError(path)
    try:

        def seq(node: cv2.FileNode) -> list[float]:
            return [node.at(i).real() for i in range(node.size())]

        T = np.array(seq(fs.getNode("T_BS").getNode("data"))).reshape(4, 4)
        fu, fv, cu, cv = seq(fs.getNode("intrinsics"))
        w, h = (int(x) for x in seq(fs.getNode("resolution")))
        if fs.getNode("distortion_model").string() != "radial-tangential":
            raise ValueError(f"{path}: only radial-tangential distortion is handled")
        dist = seq(fs.getNode("distortion_coefficients"))
        rate = fs.getNode("rate_hz").real()
    finally:
        fs.release()
    model = CameraModel(w, h, fu, fv, cu, cv, "radtan", dist, PIXEL_SIGMA_PX)
    return Cam0(model, rate, T[:3, :3], T[:3, 3])


@dataclass(frozen=True)
class Sequence:
    """The recording on the filter's time base (t = 0 at the first IMU sample) in body axes and NED."""

    imu_t_s: Array
    gyro_b_rps: Array  # (N, 3) real IMU, body FRD
    accel_b_mps2: Array
    t_s: Array  # truth epochs (20 Hz), snapped onto the IMU time grid
    imu_index: NDArray[np.int64]  # IMU sample index of each truth epoch
    pos_n_m: Array  # (M, 3) NED from the origin
    vel_n_mps: Array
    C_b_n: Array  # (M, 3, 3)
    euler_rad: Array  # (M, 3) roll, pitch, yaw
    lat_rad: Array
    lon_rad: Array
    alt_m: Array
    bias_gyro_b_rps: Array  # the dataset's reference bias estimates, body axes
    bias_accel_b_mps2: Array
    cam0: Cam0
    t0_unix_s: float

    @property
    def origin(self) -> tuple[float, float, float]:
        return math.radians(ORIGIN_LAT_DEG), math.radians(ORIGIN_LON_DEG), ORIGIN_ALT_M

    def truth_nav(self, i: int) -> NavState:
        return NavState(
            float(self.t_s[i]),
            float(self.lat_rad[i]),
            float(self.lon_rad[i]),
            float(self.alt_m[i]),
            self.vel_n_mps[i].copy(),
            self.C_b_n[i].copy(),
            self.bias_gyro_b_rps[i].copy(),
            self.bias_accel_b_mps2[i].copy(),
        )


def load_sequence(data_dir: Path | None = None) -> Sequence:
    data_dir = data_dir or paths.dataset_dir(DATASET)
    imu = euroc.load_imu(data_dir / "imu0.csv")
    tr = euroc.load_truth(data_dir / "truth_20hz.csv")
    cam0 = load_cam0(data_dir / "cam0_sensor.yaml")
    t0 = float(imu.t_s[0])
    imu_t = imu.t_s - t0
    # Truth epochs sit on the IMU grid up to the 256 ns float resolution of the nanosecond stamps.
    k = np.clip(np.searchsorted(imu_t, tr.t_s - t0), 1, len(imu_t) - 1)
    k = np.where(np.abs(imu_t[k - 1] - (tr.t_s - t0)) < np.abs(imu_t[k] - (tr.t_s - t0)), k - 1, k)
    if np.max(np.abs(imu_t[k] - (tr.t_s - t0))) > 1e-5:
        raise ValueError("truth epochs are not on the IMU time grid")
    C_s_w = np.array([quat_to_dcm(q) for q in tr.q_s_w])
    C_b_n = euroc.C_W_N @ C_s_w @ C_S_B.T
    pos_n = euroc.world_to_ned(tr.pos_w_m)
    lat0, lon0, alt0 = math.radians(ORIGIN_LAT_DEG), math.radians(ORIGIN_LON_DEG), ORIGIN_ALT_M
    lla = np.array([earth.ned_to_geodetic(p, lat0, lon0, alt0) for p in pos_n])
    return Sequence(
        imu_t,
        imu.gyro_rps @ C_S_B.T,
        imu.accel_mps2 @ C_S_B.T,
        imu_t[k],
        k.astype(np.int64),
        pos_n,
        euroc.world_to_ned(tr.vel_w_mps),
        C_b_n,
        np.array([dcm_to_euler(C) for C in C_b_n]),
        lla[:, 0],
        lla[:, 1],
        lla[:, 2],
        tr.bias_gyro_rps @ C_S_B.T,
        tr.bias_accel_mps2 @ C_S_B.T,
        cam0,
        t0,
    )


def imu_samples(seq: Sequence, t_end_s: float) -> list[ImuSample]:
    """The real IMU as increments between consecutive stamps (trapezoid of the two rate samples)."""
    t, g, a = seq.imu_t_s, seq.gyro_b_rps, seq.accel_b_mps2
    n = int(np.searchsorted(t, t_end_s + 1e-9, side="right"))
    dt = np.diff(t[:n])
    dth = 0.5 * (g[1:n] + g[: n - 1]) * dt[:, None]
    dv = 0.5 * (a[1:n] + a[: n - 1]) * dt[:, None]
    return [ImuSample(float(t[i + 1]), float(dt[i]), dth[i], dv[i], True) for i in range(n - 1)]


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


# -- filters ------------------------------------------------------------------------------------------------
def validation_config(seq: Sequence, vision: bool) -> FilterConfig:
    """FilterConfig for this dataset (see the module docstring for why the defaults do not fit)."""
    # imu0_sensor.yaml (continuous-time densities).
    gyro_nd, gyro_rw, accel_nd, accel_rw = 1.6968e-4, 1.9393e-5, 2.0e-3, 3.0e-3
    return FilterConfig(
        imu=ImuNoiseConfig(
            gyro_noise_rps_per_sqrt_hz=gyro_nd * IMU_NOISE_INFLATION,
            accel_noise_mps2_per_sqrt_hz=accel_nd * IMU_NOISE_INFLATION,
            gyro_bias_rw_rps_per_sqrt_s=gyro_rw * BIAS_RW_INFLATION,
            accel_bias_rw_mps2_per_sqrt_s=accel_rw * BIAS_RW_INFLATION,
        ),
        init=InitialSigmaConfig(
            pos_ne_m=GPS_SIGMA_POS_M,
            pos_d_m=GPS_SIGMA_POS_M,
            vel_mps=0.1,
            roll_pitch_rad=INITIAL_LEVEL_SIGMA_RAD,
            yaw_rad=INITIAL_YAW_SIGMA_RAD,
            gyro_bias_rps=GYRO_BIAS_SIGMA_RPS,
            accel_bias_mps2=ACCEL_BIAS_SIGMA_MPS2,
            min_speed_mps=0.0,
        ),
        gps=GpsConfig(
            sigma_pos_ne_m=GPS_SIGMA_POS_M,
            sigma_pos_d_m=GPS_SIGMA_POS_M,
            sigma_vel_mps=GPS_SIGMA_VEL_MPS,
            min_sigma_pos_m=0.3,
        ),
        vision=VisionConfig(
            enabled=vision,
            C_b_c=seq.cam0.C_b_c,
            lever_arm_b_m=tuple(float(x) for x in seq.cam0.lever_arm_b_m),
            min_baseline_m=VISION_MIN_BASELINE_M,
            target_baseline_m=1.0,
            max_interval_s=VISION_INTERVAL_S,
            sigma_scale=VISION_SIGMA_SCALE,
        ),
    )


def initial_state(seq: Sequence, cfg: FilterConfig, gps0: GpsFix, yaw_error_rad: float) -> tuple[NavState, Array]:
    """The common initial state (module docstring): first fix, at rest, levelled, heading off by the error."""
    n = int(np.searchsorted(seq.imu_t_s, LEVEL_WINDOW_S))
    f_b = seq.accel_b_mps2[:n].mean(axis=0)
    roll = math.atan2(-f_b[1], -f_b[2])
    pitch = math.atan2(f_b[0], math.hypot(f_b[1], f_b[2]))
    yaw = float(seq.euler_rad[0, 2]) + yaw_error_rad
    nav = NavState(0.0, gps0.lat_rad, gps0.lon_rad, gps0.alt_m, np.zeros(3), euler_to_dcm(roll, pitch, yaw))
    from companion.nav.filter import initial_covariance

    return nav, initial_covariance(cfg)


@dataclass
class RunResult:
    name: str
    t: Array  # truth epochs scored
    err: Array  # (N, 9): roll, pitch, yaw [deg], velocity NED [m/s], position NED [m]
    sd: Array  # (N, 9): the filter's 1σ of the same
    runtime_s: float
    counters: dict[str, int] = field(default_factory=dict)
    statuses: list[AidStatus] = field(default_factory=list)
    bias_gyro_err: Array | None = None  # (N, 3) estimate − reference [rad/s], body axes

    @property
    def heading_nees(self) -> Array:
        return (self.err[:, 2] / self.sd[:, 2]) ** 2


def run_navigator(
    seq: Sequence,
    cfg: FilterConfig,
    gps: list[GpsFix],
    frames: list[TrackFrame],
    t_end_s: float,
    yaw_error_rad: float,
    name: str,
) -> RunResult:
    """Our Navigator on the real IMU with the synthesized GPS (and tracks when vision is enabled)."""
    t_start = time.perf_counter()
    init, P0 = initial_state(seq, cfg, gps[0], yaw_error_rad)
    nav = Navigator(cfg, initial=init, P0=P0)
    imu = imu_samples(seq, t_end_s)
    events: list[tuple[float, int, object]] = [(s.time_s, 0, s) for s in imu]
    events += [(f.time_s, 1, f) for f in gps[1:]]
    if cfg.vision.enabled:
        events += [(f.time_s, 2, f) for f in frames if f.time_s <= t_end_s + 1e-9]
    events.sort(key=lambda e: (e[0], e[1]))
    score = {int(k): j for j, k in enumerate(seq.imu_index) if seq.t_s[j] <= t_end_s + 1e-9}
    rows_t, rows_err, rows_sd, rows_bg = [], [], [], []
    statuses: list[AidStatus] = []

    def record(j: int) -> None:
        est = nav.estimate()
        f = nav.filter
        assert est is not None and f is not None
        tr = seq.truth_nav(j)
        dx = st.error(f.nav, tr)
        eul = np.degrees(wrap_pi(est.euler_rad - seq.euler_rad[j]))
        rows_t.append(float(seq.t_s[j]))
        rows_err.append(np.concatenate([eul, dx[st.VEL], dx[st.POS]]))
        rows_sd.append(np.concatenate([np.degrees(est.sd_euler_rad), est.sd_vel_n_mps, est.sd_pos_n_m]))
        rows_bg.append(dx[st.BG])

    record(0)
    imu_k = 0
    for _, kind, item in events:
        if kind == 0:
            nav.imu(item)  # type: ignore[arg-type]
            imu_k += 1
            j = score.get(imu_k)
            if j is not None:
                record(j)
                statuses.extend(nav.pop_statuses())
        elif kind == 1:
            nav.gps(item)  # type: ignore[arg-type]
        else:
            nav.frame(item)  # type: ignore[arg-type]
    statuses.extend(nav.pop_statuses())
    runtime = time.perf_counter() - t_start
    counters = {k: v for k, v in sorted(nav.counters.items()) if k.startswith(("vision.", "gps_", "filter."))}
    return RunResult(
        name,
        np.array(rows_t),
        np.array(rows_err),
        np.array(rows_sd),
        runtime,
        counters,
        statuses,
        np.array(rows_bg),
    )


def run_pyins(
    seq: Sequence, cfg: FilterConfig, gps: list[GpsFix], t_end_s: float, yaw_error_rad: float, velocity: bool
) -> RunResult:
    """pyins' feedback EKF on the same IMU (body axes), the same GPS and the same initial state and σ."""
    import pandas as pd
    from pyins import filters, measurements, strapdown

    t_start = time.perf_counter()
    n = int(np.searchsorted(seq.imu_t_s, t_end_s + 1e-9, side="right"))
    imu = pd.DataFrame(
        np.hstack([seq.gyro_b_rps[:n], seq.accel_b_mps2[:n]]),
        index=seq.imu_t_s[:n],
        columns=["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"],
    )
    increments = strapdown.compute_increments_from_imu(imu, "rate")
    init, _ = initial_state(seq, cfg, gps[0], yaw_error_rad)
    roll, pitch, yaw = dcm_to_euler(init.C_b_n)
    pva = pd.Series(
        {
            "lat": math.degrees(init.lat_rad),
            "lon": math.degrees(init.lon_rad),
            "alt": init.alt_m,
            "VN": 0.0,
            "VE": 0.0,
            "VD": 0.0,
            "roll": math.degrees(roll),
            "pitch": math.degrees(pitch),
            "heading": math.degrees(yaw) % 360.0,
        },
        name=0.0,
    )
    from companion.validation.rtk import pyins_sensor_models

    gyro_model, accel_model = pyins_sensor_models(cfg)
    fixes = [f for f in gps[1:] if f.time_s <= t_end_s + 1e-9]
    t_fix = np.array([f.time_s for f in fixes])
    pos = pd.DataFrame(
        {
            "lat": [math.degrees(f.lat_rad) for f in fixes],
            "lon": [math.degrees(f.lon_rad) for f in fixes],
            "alt": [f.alt_m for f in fixes],
        },
        index=t_fix,
    )
    meas = [measurements.Position(pos, GPS_SIGMA_POS_M)]
    if velocity:
        vel = pd.DataFrame(np.array([f.vel_n_mps for f in fixes]), index=t_fix, columns=["VN", "VE", "VD"])
        meas.append(measurements.NedVelocity(vel, GPS_SIGMA_VEL_MPS))
    res = filters.run_feedback_filter(
        pva,
        GPS_SIGMA_POS_M,
        cfg.init.vel_mps,
        math.degrees(cfg.init.roll_pitch_rad),
        math.degrees(cfg.init.yaw_rad),
        increments,
        gyro_model,
        accel_model,
        measurements=meas,
        time_step=0.1,  # pyins' default covariance step
    )
    runtime = time.perf_counter() - t_start
    traj, traj_sd = res.trajectory, res.trajectory_sd
    sel = np.flatnonzero(seq.t_s <= min(t_end_s, float(traj.index[-1])) + 1e-9)
    ti = np.asarray(traj.index, float)
    k = np.clip(np.searchsorted(ti, seq.t_s[sel] - 1e-6), 0, len(ti) - 1)
    tr = traj.iloc[k]
    tsd = np.asarray(traj_sd.index, float)
    ksd = np.clip(np.searchsorted(tsd, seq.t_s[sel] + 1e-6, side="right") - 1, 0, len(tsd) - 1)
    sd = traj_sd.iloc[ksd]
    eul_est = np.radians(tr[["roll", "pitch", "heading"]].to_numpy())
    eul_err = np.degrees(wrap_pi(eul_est - seq.euler_rad[sel]))
    pos_err = []
    for (lat, lon, alt), j in zip(tr[["lat", "lon", "alt"]].to_numpy(), sel, strict=True):
        pos_err.append(
            earth.ned_offset(math.radians(lat), math.radians(lon), alt, seq.lat_rad[j], seq.lon_rad[j], seq.alt_m[j])
        )
    vel_err = tr[["VN", "VE", "VD"]].to_numpy() - seq.vel_n_mps[sel]
    err = np.column_stack([eul_err, vel_err, np.array(pos_err)])
    sdv = sd[["roll", "pitch", "heading", "VN", "VE", "VD", "north", "east", "down"]].to_numpy()
    name = "pyins (GPS position + velocity)" if velocity else "pyins (GPS position)"
    return RunResult(name, seq.t_s[sel], err, sdv, runtime)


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


# -- scoring, figures, command --------------------------------------------------------------------------
def summarize(r: RunResult, after_s: float = SCORE_AFTER_S) -> dict[str, float | int | str]:
    w = r.t >= after_s
    nees = r.heading_nees[w]
    out: dict[str, float | int | str] = {
        "name": r.name,
        "scored_from_s": after_s,
        "scored_to_s": float(r.t[-1]),
        "epochs": int(w.sum()),
        "heading_rms_deg": rms(r.err[w, 2]),
        "heading_max_deg": float(np.max(np.abs(r.err[w, 2]))) if w.any() else float("nan"),
        "roll_rms_deg": rms(r.err[w, 0]),
        "pitch_rms_deg": rms(r.err[w, 1]),
        "velocity_rms_mps": rms(np.linalg.norm(r.err[w, 3:6], axis=1)),
        "position_rms_m": rms(np.linalg.norm(r.err[w, 6:9], axis=1)),
        "heading_sd_median_deg": float(np.median(r.sd[w, 2])) if w.any() else float("nan"),
        "heading_nees_mean": float(np.mean(nees)) if w.any() else float("nan"),
        "heading_nees_frac_below_chi2_95": float(np.mean(nees <= CHI2_1_95)) if w.any() else float("nan"),
        "runtime_s": r.runtime_s,
    }
    if r.bias_gyro_err is not None and w.any():
        out["gyro_bias_err_rms_rps"] = [rms(r.bias_gyro_err[w, i]) for i in range(3)]  # type: ignore[assignment]
    if r.counters:
        out["counters"] = r.counters  # type: ignore[assignment]
    return out


def monte_carlo_anees(results: list[RunResult], after_s: float = SCORE_AFTER_S) -> dict[str, float | list[float]]:
    """Heading ANEES over runs at each epoch, averaged over t ≥ after_s, with the 95% χ² bounds of the mean."""
    n = min(len(r.t) for r in results)
    t = results[0].t[:n]
    nees = np.mean([r.heading_nees[:n] for r in results], axis=0)
    m = len(results)
    lo, hi = anees_bounds(m, 1)
    w = t >= after_s
    return {
        "runs": m,
        "heading_anees": float(np.mean(nees[w])),
        "heading_anees_bounds_95": [float(lo), float(hi)],
        "heading_anees_frac_in_bounds": float(np.mean((nees[w] >= lo) & (nees[w] <= hi))),
        "heading_rms_deg_per_run": [rms(r.err[r.t >= after_s, 2]) for r in results],
        "window_s": [after_s, float(t[-1])],
    }


def plot_run(r: RunResult, path: Path) -> None:
    """Errors against the Vicon truth with the filter's ±3σ (attitude, velocity, position)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 3, figsize=(13, 8.5), sharex=True)
    groups = [
        ("attitude error [deg]", [0, 1, 2], ["roll", "pitch", "heading"]),
        ("velocity error [m/s]", [3, 4, 5], ["north", "east", "down"]),
        ("position error [m]", [6, 7, 8], ["north", "east", "down"]),
    ]
    late = r.t > 5.0
    for row, (label, idx, names) in enumerate(groups):
        for col, (i, nm) in enumerate(zip(idx, names, strict=True)):
            ax = axes[row, col]
            ax.fill_between(r.t, -3 * r.sd[:, i], 3 * r.sd[:, i], color="tab:blue", alpha=0.15, label="±3σ")
            ax.plot(r.t, r.err[:, i], color="tab:red", lw=0.9, label="error")
            ax.axhline(0, color="k", lw=0.5)
            ax.axvline(SCORE_AFTER_S, color="grey", lw=0.5, ls=":")
            ax.set_title(nm, fontsize=9)
            if col == 0:
                ax.set_ylabel(label)
            if late.any():
                lim = max(np.percentile(np.abs(r.err[late, i]), 99) * 1.5, 3 * np.median(r.sd[late, i]), 1e-3)
                ax.set_ylim(-lim, lim)
        axes[row, 0].legend(loc="upper right", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    s = summarize(r)
    fig.suptitle(
        f"EuRoC V1_01, real IMU: {r.name} — heading RMS after {SCORE_AFTER_S:.0f} s {s['heading_rms_deg']:.2f}°, "
        f"roll {s['roll_rms_deg']:.2f}°, pitch {s['pitch_rms_deg']:.2f}°"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_nees(r: RunResult, path: Path, mc: dict | None, mc_nees: tuple[Array, Array] | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    ax.semilogy(r.t, np.maximum(r.heading_nees, 1e-6), lw=0.7, color="tab:red", label=f"{r.name}: heading NEES")
    ax.axhline(CHI2_1_95, color="tab:red", ls="--", lw=0.8, label="χ²₁ 95%")
    if mc is not None and mc_nees is not None:
        t, nees = mc_nees
        lo, hi = mc["heading_anees_bounds_95"]
        ax.semilogy(t, nees, lw=1.0, color="tab:blue", label=f"ANEES over {mc['runs']} runs")
        ax.axhspan(lo, hi, color="tab:blue", alpha=0.15, label="ANEES 95% bounds")
    ax.axvline(SCORE_AFTER_S, color="grey", lw=0.5, ls=":")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("NEES")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _generators(seed: int) -> dict[str, np.random.Generator]:
    names = ("gps", "landmarks", "pixels", "initial", "real_gps")
    return {n: np.random.default_rng(np.random.SeedSequence([seed, i])) for i, n in enumerate(names)}


def run_validation(
    out: Path,
    seed: int = 0,
    duration_s: float | None = None,
    peer: bool = True,
    runs: int = 1,
    data_dir: Path | None = None,
    progress: bool = True,
) -> dict:
    """Everything the command reports: writes ``metrics.json`` and the figures into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    seq = load_sequence(data_dir)
    t_end = float(seq.t_s[-1]) if duration_s is None else min(float(duration_s), float(seq.t_s[-1]))
    log = print if progress else (lambda *a, **k: None)
    yaw0 = math.radians(INITIAL_YAW_ERROR_DEG)

    g = _generators(seed)
    gps = synthesize_gps(seq, g["gps"], t_end)
    t0 = time.perf_counter()
    tracks = synthesize_tracks(seq, room_landmarks(g["landmarks"]), g["pixels"], t_end)
    synth_s = time.perf_counter() - t0
    n_tracks = [len(f.ids) for f in tracks.frames]
    log(f"synthesized {len(gps)} GPS fixes, {len(tracks.frames)} frames ({synth_s:.1f} s)")

    results = [
        run_navigator(seq, validation_config(seq, True), gps, tracks.frames, t_end, yaw0, "ours, vision"),
        run_navigator(seq, validation_config(seq, False), gps, tracks.frames, t_end, yaw0, "ours, no vision"),
    ]
    log(f"ours: vision {results[0].runtime_s:.1f} s, no vision {results[1].runtime_s:.1f} s")
    if peer:
        for vel in (False, True):
            results.append(run_pyins(seq, validation_config(seq, False), gps, t_end, yaw0, vel))
            log(f"{results[-1].name}: {results[-1].runtime_s:.1f} s")

    mc = None
    mc_nees = None
    if runs > 1:
        mc_results = [results[0]]
        for k in range(1, runs):
            gk = _generators(seed + k)
            yaw_k = float(gk["initial"].normal(0.0, INITIAL_YAW_SIGMA_RAD))
            gps_k = synthesize_gps(seq, gk["gps"], t_end)
            tr_k = synthesize_tracks(seq, room_landmarks(gk["landmarks"]), gk["pixels"], t_end)
            mc_results.append(
                run_navigator(seq, validation_config(seq, True), gps_k, tr_k.frames, t_end, yaw_k, f"run {k}")
            )
            log(f"monte carlo run {k}/{runs - 1}: heading RMS {summarize(mc_results[-1])['heading_rms_deg']:.2f}°")
        mc = monte_carlo_anees(mc_results)
        n = min(len(r.t) for r in mc_results)
        mc_nees = (mc_results[0].t[:n], np.mean([r.heading_nees[:n] for r in mc_results], axis=0))

    real = run_real_frames(seq, g["real_gps"], data_dir)
    real_vision = [s for s in real.statuses if s.source == "vision"]
    real_reasons: dict[str, int] = {}
    for s in real_vision:
        real_reasons[s.reason] = real_reasons.get(s.reason, 0) + 1
    real_attempts = [
        {"time_s": s.time_s, "reason": s.reason, **s.extra}
        for s in real_vision
        if s.reason not in ("keyframe", "waiting_baseline")
    ]

    summaries = [summarize(r) for r in results]
    metrics = {
        "dataset": "EuRoC MAV V1_01 (Vicon Room 1 01 easy)",
        "seed": seed,
        "duration_s": t_end,
        "score_after_s": SCORE_AFTER_S,
        "origin_deg_m": [ORIGIN_LAT_DEG, ORIGIN_LON_DEG, ORIGIN_ALT_M],
        "initial_yaw_error_deg": INITIAL_YAW_ERROR_DEG,
        "gps": {"rate_hz": GPS_RATE_HZ, "sigma_pos_m": GPS_SIGMA_POS_M, "sigma_vel_mps": GPS_SIGMA_VEL_MPS},
        "tracks": {
            "pixel_sigma_px": PIXEL_SIGMA_PX,
            "landmarks": len(tracks.landmarks_w),
            "per_frame_min_median_max": [int(np.min(n_tracks)), int(np.median(n_tracks)), int(np.max(n_tracks))],
            "synthesis_s": synth_s,
        },
        "heading_rms_bar_deg": HEADING_RMS_BAR_DEG,
        "bar_met": bool(summaries[0]["heading_rms_deg"] <= HEADING_RMS_BAR_DEG),
        "runs": summaries,
        "monte_carlo": mc,
        "real_frames": {
            "frames": sum(1 for s in real_vision),
            "fused": sum(1 for s in real_vision if s.fused),
            "reasons": real_reasons,
            "attempts": real_attempts,
            "min_baseline_m": VISION_MIN_BASELINE_M,
        },
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    for r in results:
        slug = r.name.replace(",", "").replace("(", "").replace(")", "").replace("+", "").replace(" ", "_")
        plot_run(r, out / f"{'_'.join(filter(None, slug.split('_')))}.png")
    plot_nees(results[0], out / "heading_nees.png", mc, mc_nees)
    return metrics


def print_table(m: dict) -> None:
    print(
        f"EuRoC V1_01, real IMU, synthesized GPS (1 Hz, {GPS_SIGMA_POS_M} m) and cam0 tracks; "
        f"{m['duration_s']:.1f} s, scored after {m['score_after_s']:.0f} s, seed {m['seed']}"
    )
    hdr = f"  {'run':<34} {'heading':>8} {'roll':>7} {'pitch':>7} {'hdg NEES':>9} {'≤χ²95':>6} {'time':>7}"
    print(hdr)
    print(f"  {'':<34} {'RMS [°]':>8} {'RMS [°]':>7} {'RMS [°]':>7} {'mean':>9} {'frac':>6} {'[s]':>7}")
    for s in m["runs"]:
        print(
            f"  {s['name']:<34} {s['heading_rms_deg']:8.2f} {s['roll_rms_deg']:7.2f} {s['pitch_rms_deg']:7.2f} "
            f"{s['heading_nees_mean']:9.2f} {s['heading_nees_frac_below_chi2_95']:6.2f} {s['runtime_s']:7.1f}"
        )
    mc = m.get("monte_carlo")
    if mc:
        lo, hi = mc["heading_anees_bounds_95"]
        print(
            f"  heading ANEES over {mc['runs']} runs: {mc['heading_anees']:.2f} (95% bounds [{lo:.2f}, {hi:.2f}], "
            f"{mc['heading_anees_frac_in_bounds']:.0%} of epochs inside); heading RMS per run "
            + " ".join(f"{x:.2f}" for x in mc["heading_rms_deg_per_run"])
        )
    rf = m["real_frames"]
    print(
        f"  real cam0 frames: {rf['frames']} vision records, {rf['fused']} fused; "
        + ", ".join(f"{k} {v}" for k, v in sorted(rf["reasons"].items()))
    )
    verdict = "met" if m["bar_met"] else "NOT met"
    bar, after = m["heading_rms_bar_deg"], m["score_after_s"]
    print(f"  bar: heading RMS with vision ≤ {bar:.1f}° after {after:.0f} s: {verdict}")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output directory (metrics.json, figures)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthesized GPS, landmarks and pixel noise")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="use the first S seconds only")
    p.add_argument("--no-peer", action="store_true", help="do not run pyins")
    p.add_argument("--runs", type=int, default=1, help="Monte Carlo runs with vision for the heading ANEES")
    p.add_argument("--data", type=Path, default=None, help="the euroc_v1_01 folder (default: `companion data where`)")


def run_args(args: argparse.Namespace) -> int:
    if args.duration is not None and args.duration <= SCORE_AFTER_S:
        print(f"companion: error: --duration must exceed {SCORE_AFTER_S:.0f} s (scored after)", file=sys.stderr)
        return 2
    if args.runs < 1:
        print("companion: error: --runs must be at least 1", file=sys.stderr)
        return 2
    try:
        args.data = paths.given_or_found(args.data, DATASET, "imu0.csv")
    except paths.DataNotFoundError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    if not (args.data / "imu0.csv").is_file():
        print(f"companion: error: EuRoC data not found in {args.data}", file=sys.stderr)
        return 2
    if not make_out_dir(args.out):
        return 2
    peer = not args.no_peer
    if peer:
        try:
            import pyins  # noqa: F401
        except ImportError:
            print("companion: error: pyins (python-ins) is not installed; use --no-peer", file=sys.stderr)
            return 2
    m = run_validation(args.out, args.seed, args.duration, peer, args.runs, args.data)
    print_table(m)
    print(f"wrote {args.out / 'metrics.json'} and figures")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = _Parser(
        prog="companion validate euroc",
        description="Vision-aided INS on the real EuRoC V1_01 IMU with synthesized GPS and cam0 tracks: our filter "
        "with and without vision, pyins as peer, scored against the Vicon truth.",
    )
    add_arguments(p)
    return run_args(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
