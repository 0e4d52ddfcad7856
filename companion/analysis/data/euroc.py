"""EuRoC MAV "Vicon Room 1 01": the ADIS16448 IMU stream and the 20 Hz reference state.

IMU CSV: timestamp [ns], gyro x, y, z [rad/s], accel x, y, z [m/s²] in the IMU frame S. Truth CSV: time [ns],
position [m] and velocity [m/s] in the Vicon world frame (gravity-aligned, z up), the quaternion (w, x, y, z)
rotating IMU-frame vectors into the world frame, gyro and accelerometer biases. ``world_to_ned`` maps the world
frame (x, y, z up) to NED at a chosen origin: north = y, east = x, down = −z (a fixed, documented choice: the
world yaw origin is arbitrary).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: World (ENU-like: x, y, z up) → NED: n = y, e = x, d = −z.
C_W_N = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class EurocImu:
    t_s: Array
    gyro_rps: Array  # (N, 3) IMU frame
    accel_mps2: Array  # (N, 3)


@dataclass(frozen=True)
class EurocTruth:
    t_s: Array
    pos_w_m: Array  # (N, 3) world frame
    q_s_w: Array  # (N, 4) w, x, y, z: IMU frame → world
    vel_w_mps: Array
    bias_gyro_rps: Array
    bias_accel_mps2: Array


def load_imu(path: Path) -> EurocImu:
    a = np.loadtxt(path, delimiter=",", comments="#")
    return EurocImu(a[:, 0] * 1e-9, a[:, 1:4], a[:, 4:7])


def load_truth(path: Path) -> EurocTruth:
    a = np.loadtxt(path, delimiter=",", comments="#")
    return EurocTruth(a[:, 0] * 1e-9, a[:, 1:4], a[:, 4:8], a[:, 8:11], a[:, 11:14], a[:, 14:17])


def world_to_ned(v_w: Array) -> Array:
    return np.asarray(v_w) @ C_W_N.T
