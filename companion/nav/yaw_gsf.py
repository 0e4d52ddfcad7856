"""Yaw from GPS velocity and the IMU, without a magnetometer, camera or forward flight: a Gaussian-sum filter.

The method of PX4's EKF2 and ArduPilot's EKF3 (``EKFGSF_yaw``, PX4-Autopilot src/modules/ekf2/EKF/yaw_estimator/
EKFGSF_yaw.cpp): a bank of N small EKFs with states [v_N, v_E, ψ], their yaws spread evenly over the circle. Each
integrates the IMU's horizontal specific force rotated by its own ψ and is corrected by the GPS velocity; the
likelihood of its innovations weights it. Only the model whose ψ is right predicts the velocity change of a
horizontal manoeuvre (take-off, sideways flight, a stop), so the weights collapse on it and the Gaussian sum's
yaw and variance converge. In hover every model predicts the same (zero) change and the sum stays uninformative.

Unlike PX4, the tilt is not the bank's own complementary filter: the caller levels the increments with the main
filter's roll and pitch, which are observable without heading (gravity) and better than a complementary filter's.
ψ is the rotation about down (the filter's φ_D), so the caller's yaw increment is the n-frame z part of Δθ.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .config import GsfConfig

Array = NDArray[np.float64]


class YawGsf:
    """The bank. Feed :meth:`imu` with levelled increments, :meth:`gps_velocity` with each fix's velocity; read
    :attr:`yaw_rad` and :attr:`var_rad2` (inf until the first velocity)."""

    def __init__(self, cfg: GsfConfig | None = None) -> None:
        self.cfg = cfg or GsfConfig()
        n = self.cfg.models
        if n < 2:
            raise ValueError(f"a Gaussian sum needs at least 2 models, not {n}")
        self.X = np.zeros((n, 3))
        self.cov = np.zeros((n, 3, 3))
        self.w = np.full(n, 1.0 / n)
        self.started = False
        self.yaw_rad = 0.0
        self.var_rad2 = math.inf
        self._acc = [0.0, 0.0, 0.0, 0.0]  # Σ Rz(ψ_acc) Δv_level (N, E), ψ_acc, Σ dt since the last bank step

    def reset(self) -> None:
        self.__init__(self.cfg)  # type: ignore[misc]

    def imu(self, dv_level_n: float, dv_level_e: float, dyaw_rad: float, dt_s: float) -> None:
        """One IMU interval: the velocity increment in the level frame of the vehicle's heading (tilt removed,
        gravity irrelevant: only its horizontal part) and the rotation about down. Summed in floats; the bank
        steps once ``step_s`` has accumulated (each model's increment is then exactly Rz(ψ_i) times the sum)."""
        if not self.started:
            return
        a = self._acc
        c, s = math.cos(a[2]), math.sin(a[2])
        a[0] += c * dv_level_n - s * dv_level_e
        a[1] += s * dv_level_n + c * dv_level_e
        a[2] += dyaw_rad
        a[3] += dt_s
        if a[3] >= self.cfg.step_s - 1e-9:
            self._predict()

    def _predict(self) -> None:
        a, cfg = self._acc, self.cfg
        dvl, dyaw, T = np.array(a[:2]), a[2], a[3]
        self._acc = [0.0, 0.0, 0.0, 0.0]
        if T <= 0.0:
            return
        psi = self.X[:, 2]
        c, s = np.cos(psi), np.sin(psi)
        dvn = c * dvl[0] - s * dvl[1]
        dve = s * dvl[0] + c * dvl[1]
        # F = ∂(x + Rz(ψ)Δv)/∂x: the yaw column is ∂(Rz(ψ)Δv)/∂ψ = (−Δv_E, Δv_N)
        F = np.zeros((len(psi), 3, 3))
        F[:, 0, 0] = F[:, 1, 1] = F[:, 2, 2] = 1.0
        F[:, 0, 2], F[:, 1, 2] = -dve, dvn
        q = np.array([cfg.accel_noise_mps2_per_sqrt_hz**2] * 2 + [cfg.gyro_noise_rps_per_sqrt_hz**2]) * T
        self.cov = F @ self.cov @ F.transpose(0, 2, 1) + np.diag(q)
        self.X[:, 0] += dvn
        self.X[:, 1] += dve
        self.X[:, 2] = (psi + dyaw + math.pi) % (2.0 * math.pi) - math.pi

    def gps_velocity(self, vel_ne_mps: Array, sigma_mps: float) -> None:
        """Correct every model with a horizontal GPS velocity (σ per axis), reweight, recompute the sum."""
        cfg = self.cfg
        v = np.asarray(vel_ne_mps, float)[:2]
        r = max(float(sigma_mps), cfg.min_sigma_vel_mps) ** 2
        if not self.started:
            n = cfg.models
            inc = 2.0 * math.pi / n
            self.X[:, :2] = v
            self.X[:, 2] = -math.pi + inc * (0.5 + np.arange(n))
            self.cov[:] = np.diag([r, r, (0.5 * inc) ** 2])
            self.w[:] = 1.0 / n
            self.started = True
            self.var_rad2 = (math.pi / 2.0) ** 2  # PX4's starting value: no information yet
            return
        self._predict()  # the increments summed so far belong before this fix
        P = self.cov
        S = P[:, :2, :2] + r * np.eye(2)
        y = self.X[:, :2] - v
        S_inv = np.linalg.inv(S)
        nis = np.einsum("ni,nij,nj->n", y, S_inv, y)
        det = np.linalg.det(S)
        if not (np.all(np.isfinite(nis)) and np.all(det > 0.0)):
            return  # a model's innovation variance broke: no reweighting on this fix (as PX4's bad_update)
        clip = nis > cfg.innovation_clip**2
        y[clip] *= np.sqrt(cfg.innovation_clip**2 / nis[clip])[:, None]
        nis = np.minimum(nis, cfg.innovation_clip**2)
        K = P[:, :, :2] @ S_inv  # (n, 3, 2)
        self.X -= np.einsum("nij,nj->ni", K, y)
        self.X[:, 2] = (self.X[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
        P = P - K @ P[:, :2, :]
        P = 0.5 * (P + P.transpose(0, 2, 1))
        idx = np.arange(3)
        P[:, idx, idx] = np.maximum(P[:, idx, idx], 1e-6)
        self.cov = P
        lik = np.exp(-0.5 * nis) / (2.0 * math.pi * np.sqrt(det))
        w = np.maximum(lik * self.w, cfg.min_weight)
        self.w = w / w.sum()
        psi = self.X[:, 2]
        self.yaw_rad = math.atan2(float(self.w @ np.sin(psi)), float(self.w @ np.cos(psi)))
        d = (psi - self.yaw_rad + math.pi) % (2.0 * math.pi) - math.pi
        var = float(self.w @ (P[:, 2, 2] + d**2))
        if not (math.isfinite(var) and var > 0.0):
            self.reset()  # as PX4: start again rather than report a broken sum
            return
        self.var_rad2 = var

    @property
    def sd_rad(self) -> float:
        return math.sqrt(self.var_rad2)
