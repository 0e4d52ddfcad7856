"""Rotation helpers: skew matrices, rotation vectors, DCM ⇄ quaternion ⇄ ZYX Euler (conventions in nav/__init__)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]

#: Body FRD → camera (OpenCV) for a nose camera along the roll axis: c_x = b_y, c_y = b_z, c_z = b_x.
C_B_C_NOSE: Mat3 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def skew(v: Vec3) -> Mat3:
    """[v×]: the matrix with ``skew(a) @ b == cross(a, b)``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotvec_to_dcm(rv: Vec3) -> Mat3:
    """exp([rv×]) by Rodrigues' formula, accurate for tiny angles too."""
    x, y, z = float(rv[0]), float(rv[1]), float(rv[2])
    a2 = x * x + y * y + z * z
    if a2 < 1e-12:
        # Taylor series: sin(a)/a ≈ 1 − a²/6, (1 − cos a)/a² ≈ 1/2 − a²/24.
        s = 1.0 - a2 / 6.0
        c = 0.5 - a2 / 24.0
    else:
        a = math.sqrt(a2)
        s = math.sin(a) / a
        c = (1.0 - math.cos(a)) / a2
    return np.array(
        [
            [1.0 - c * (y * y + z * z), c * x * y - s * z, c * x * z + s * y],
            [c * x * y + s * z, 1.0 - c * (x * x + z * z), c * y * z - s * x],
            [c * x * z - s * y, c * y * z + s * x, 1.0 - c * (x * x + y * y)],
        ]
    )


def dcm_to_rotvec(C: Mat3) -> Vec3:
    """log of a rotation matrix as a rotation vector (inverse of :func:`rotvec_to_dcm`), accurate up to π."""
    w = np.array([C[2, 1] - C[1, 2], C[0, 2] - C[2, 0], C[1, 0] - C[0, 1]])
    s = 0.5 * math.sqrt(float(w @ w))
    c = 0.5 * (float(np.trace(C)) - 1.0)
    a = math.atan2(s, c)  # well conditioned everywhere, unlike acos near π
    if a < 1e-6:
        return 0.5 * (1.0 + a * a / 6.0) * w
    if c > 0.0:
        return (a / (2.0 * s)) * w
    # Beyond π/2 take the axis from the symmetric part, (1 − cos a) k kᵀ, and its sign from the antisymmetric.
    B = 0.5 * (C + C.T) - c * np.eye(3)
    k = int(np.argmax(np.diag(B)))
    axis = B[:, k] / np.linalg.norm(B[:, k])
    if axis @ w < 0.0:
        axis = -axis
    return a * axis


def euler_to_dcm(roll: float, pitch: float, yaw: float) -> Mat3:
    """C_b_n from ZYX Euler angles [rad]: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
            [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
            [-sp, sr * cp, cr * cp],
        ]
    )


def dcm_to_euler(C_b_n: Mat3) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of C_b_n; yaw in (−π, π]."""
    (c00, _, _), (c10, _, _), (c20, c21, c22) = C_b_n.tolist()  # floats: numpy scalar indexing costs more
    roll = math.atan2(c21, c22)
    pitch = -math.asin(max(-1.0, min(1.0, c20)))
    yaw = math.atan2(c10, c00)
    return roll, pitch, yaw


def euler_jacobian_phi(C_b_n: Mat3, euler: tuple[float, float, float] | None = None) -> NDArray[np.float64]:
    """J with d[roll, pitch, yaw] ≈ J @ phi for the attitude error phi (C_hat = exp(−[phi×]) C).

    Used to turn the filter's phi covariance into Euler-angle sigmas. The estimated Euler angles move by
    −E⁻¹ phi, where E maps Euler rates to the n-frame angular velocity; pitch near ±90° makes this singular.
    """
    return np.array(euler_jacobian_rows(C_b_n, euler))


def euler_jacobian_rows(
    C_b_n: Mat3, euler: tuple[float, float, float] | None = None
) -> tuple[tuple[float, float, float], ...]:
    """:func:`euler_jacobian_phi` as rows of floats (for the per-epoch σ, where numpy's call costs dominate)."""
    _roll, pitch, yaw = dcm_to_euler(C_b_n) if euler is None else euler
    cp = math.cos(pitch)
    cp = math.copysign(max(abs(cp), 1e-9), cp)
    tp = math.sin(pitch) / cp
    cy, sy = math.cos(yaw), math.sin(yaw)
    # −E⁻¹, E mapping Euler rates to the n-frame angular velocity
    return (
        (-(cy / cp), -(sy / cp), -0.0),
        (sy, -cy, -0.0),
        (-(cy * tp), -(sy * tp), -1.0),
    )


def quat_to_dcm(q: NDArray[np.float64]) -> Mat3:
    """Hamilton scalar-first quaternion → DCM (q_b_n → C_b_n)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def dcm_to_quat(C: Mat3) -> NDArray[np.float64]:
    """DCM → Hamilton scalar-first unit quaternion with w ≥ 0."""
    tr = float(np.trace(C))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (C[2, 1] - C[1, 2]) / s, (C[0, 2] - C[2, 0]) / s, (C[1, 0] - C[0, 1]) / s])
    else:
        k = int(np.argmax(np.diag(C)))
        if k == 0:
            s = 2.0 * math.sqrt(1.0 + C[0, 0] - C[1, 1] - C[2, 2])
            q = np.array([(C[2, 1] - C[1, 2]) / s, 0.25 * s, (C[0, 1] + C[1, 0]) / s, (C[0, 2] + C[2, 0]) / s])
        elif k == 1:
            s = 2.0 * math.sqrt(1.0 + C[1, 1] - C[0, 0] - C[2, 2])
            q = np.array([(C[0, 2] - C[2, 0]) / s, (C[0, 1] + C[1, 0]) / s, 0.25 * s, (C[1, 2] + C[2, 1]) / s])
        else:
            s = 2.0 * math.sqrt(1.0 + C[2, 2] - C[0, 0] - C[1, 1])
            q = np.array([(C[1, 0] - C[0, 1]) / s, (C[0, 2] + C[2, 0]) / s, (C[1, 2] + C[2, 1]) / s, 0.25 * s])
    if q[0] < 0:
        q = -q
    return q / np.linalg.norm(q)


def orthonormalize(C: Mat3) -> Mat3:
    """Nearest rotation matrix (SVD), to remove round-off drift of a propagated DCM."""
    U, _, Vt = np.linalg.svd(C)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] = -U[:, -1]
        R = U @ Vt
    return R


def wrap_pi(a: float | NDArray[np.float64]) -> float | NDArray[np.float64]:
    """Wrap an angle [rad] into [−π, π)."""
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi
