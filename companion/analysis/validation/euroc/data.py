"""The sequence: EuRoC V1_01's IMU, Vicon truth and cam0 calibration on a geodetic origin, and the validation's
constants."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from companion.analysis.data import euroc, paths
from companion.camera.model import CameraModel
from companion.nav import earth
from companion.nav.rotation import dcm_to_euler, quat_to_dcm
from companion.nav.types import ImuSample, NavState

Array = NDArray[np.float64]

DATASET = "euroc_v1_01"  # found through companion.analysis.data.paths (COMPANION_DATA, ../shared/data, the fetch cache)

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
# The window's pairs whose direction is less certain than this are refused: their NIS at the truth poses has heavy
# tails (docs/vision_window.md); 3° and 5° tried on seeds 0–9 (in-sample), 5° kept.
VISION_WINDOW_MAX_DIRECTION_SD_DEG = 5.0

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
