"""Camera intrinsics and lens distortion: pixel positions → undistorted normalized coordinates (u = x/z, v = y/z)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

DISTORTION_MODELS = ("none", "radtan", "equidistant")

#: The simulator's camera (docs/design.md §4): 640×480 with a 40° horizontal field of view.
SIM_FOCAL_PX = 320.0 / math.tan(math.radians(20.0))

# OpenCV's undistortion is a fixed-point iteration; its default (5 iterations) leaves errors of 1e-4 and more
# near the corners of a strongly distorted lens. These criteria converge to machine precision instead.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)


@dataclass
class CameraModel:
    """Pinhole intrinsics [px] with OpenCV's distortion models; defaults are the simulator's camera."""

    width_px: int = 640
    height_px: int = 480
    fx_px: float = SIM_FOCAL_PX
    fy_px: float = SIM_FOCAL_PX
    cx_px: float = 320.0
    cy_px: float = 240.0
    distortion: str = "none"  # "none" | "radtan" (k1 k2 p1 p2 [k3]) | "equidistant" (fisheye k1..k4)
    distortion_coeffs: list[float] = field(default_factory=list)
    sigma_px: float = 1.0  # 1σ feature detection noise published with every frame [px]
    camera_id: int = 0

    @property
    def K(self) -> NDArray[np.float64]:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> NDArray[np.float64]:
        return np.asarray(self.distortion_coeffs, dtype=np.float64)

    def undistort(self, px: NDArray[np.floating]) -> NDArray[np.float64]:
        """(N, 2) pixel positions → (N, 2) undistorted normalized coordinates."""
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if len(p) == 0:
            return np.zeros((0, 2))
        if self.distortion == "none" or not np.any(self.D):
            return (p - (self.cx_px, self.cy_px)) / (self.fx_px, self.fy_px)
        src = p.reshape(-1, 1, 2)
        if self.distortion == "equidistant":
            out = cv2.fisheye.undistortPoints(src, self.K, self.D, criteria=_UNDISTORT_CRITERIA)
        else:
            out = cv2.undistortPoints(src, self.K, self.D, criteria=_UNDISTORT_CRITERIA)
        return out.reshape(-1, 2).astype(np.float64)
