"""Vision measurement: the camera's translation direction on the image plane (paper eqs. 7–11, 16–23).

Measured (u_T, v_T) comes from the tracks by :func:`companion.nav.epipolar.solve_translation`; predicted
(û_T, v̂_T) from the filter's own solution at the two frame times: the clone at the keyframe and the current
state (docs/design.md §3.6), not from two raw GPS fixes. R_c is the camera rotation between the frames from the
filter's two attitudes, which is the bias-corrected gyro integral of eqs. 4–6 (see
:func:`companion.nav.epipolar.camera_rotation_from_gyro`) with Earth-rate compensation and the filter's
corrections; its error therefore appears in H through the two attitude errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import earth
from .config import VisionConfig
from .epipolar import EpipolarSolution, refine_motion, solve_translation
from .gps import Measurement
from .rotation import skew
from .state import ATT, N_STATE, POS, VEL, clone_slices
from .types import NavState, SolutionReason, TrackFrame

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class VisionGeometry:
    """Predicted quantities between keyframe (1) and current frame (2)."""

    T_n1: Array  # camera displacement 1 → 2, NED at the keyframe [m]
    T_c1: Array  # the same in camera-1 axes (eq. 9, with C_e^n = (C_n^e)ᵀ)
    R_c: Array  # C_c2^c1
    C_n_c1: Array


def predict_geometry(key: NavState, cur: NavState, cfg: VisionConfig) -> VisionGeometry:
    """Camera positions by eq. 7 in ECEF, their difference mapped to the keyframe's NED and camera axes."""
    lever = np.asarray(cfg.lever_arm_b_m, float)
    Cne1 = earth.C_n_e(key.lat_rad, key.lon_rad)
    Cne2 = earth.C_n_e(cur.lat_rad, cur.lon_rad)
    p1 = earth.geodetic_to_ecef(key.lat_rad, key.lon_rad, key.alt_m) + Cne1 @ (key.C_b_n @ lever)
    p2 = earth.geodetic_to_ecef(cur.lat_rad, cur.lon_rad, cur.alt_m) + Cne2 @ (cur.C_b_n @ lever)
    T_n1 = Cne1.T @ (p2 - p1)
    C_n_c1 = cfg.C_b_c @ key.C_b_n.T
    # n moves with the vehicle: the rotation relative to the Earth-fixed scene includes C_n2^n1.
    R_c = C_n_c1 @ (Cne1.T @ Cne2) @ cur.C_b_n @ cfg.C_b_c.T
    return VisionGeometry(T_n1, C_n_c1 @ T_n1, R_c, C_n_c1)


def direction_sd_rad(uv_T: Array, cov_uv: Array) -> float:
    """Largest 1σ of the translation direction's angle [rad] from the covariance of (u_T, v_T): the direction
    t = (u_T, v_T, 1) moves by at most |δuv| / |t| radians."""
    return math.sqrt(max(float(np.linalg.eigvalsh(cov_uv)[-1]), 0.0) / (1.0 + float(uv_T @ uv_T)))


def vision_measurement(
    key: NavState,
    cur: NavState,
    key_frame: TrackFrame,
    frame: TrackFrame,
    dt_back: float,
    cfg: VisionConfig,
    rng: np.random.Generator,
    slot: int = 0,
    n_state: int = N_STATE,
) -> tuple[Measurement | None, SolutionReason, EpipolarSolution | None, VisionGeometry]:
    """(y, H, R) of the translation-direction measurement, or None and the reason it is refused.

    ``key`` is clone ``slot``'s nominal state at the keyframe time, ``cur`` the nominal state at the frame time
    (``dt_back`` before the filter's current time, which sets the velocity column of H); H has ``n_state``
    columns.
    """
    CPOS, CATT = clone_slices(slot)
    geo = predict_geometry(key, cur, cfg)
    T_n, T_c = geo.T_n1, geo.T_c1
    baseline = float(np.linalg.norm(T_n))
    if baseline < cfg.min_baseline_m:
        return None, "low_baseline", None, geo
    if T_c[2] < baseline * math.cos(math.radians(cfg.max_off_axis_deg)):
        return None, "translation_off_axis", None, geo
    _, i1, i2 = np.intersect1d(key_frame.ids, frame.ids, assume_unique=True, return_indices=True)
    if len(i1) < cfg.min_tracks:
        return None, "too_few_tracks", None, geo
    sigma = frame.sigma_norm * cfg.sigma_scale
    sol = solve_translation(
        key_frame.uv[i1],
        frame.uv[i2],
        geo.R_c,
        sigma,
        rng,
        ransac_iters=cfg.ransac_iters,
        inlier_chi2=cfg.inlier_chi2,
        min_inliers=cfg.min_inliers,
        min_parallax=cfg.min_parallax,
        min_flow_sigmas=cfg.min_flow_sigmas,
    )
    if not sol.ok:
        return None, sol.reason, sol, geo
    motion = None
    if cfg.estimate_rotation:
        motion = refine_motion(key_frame.uv[i1], frame.uv[i2], geo.R_c, sigma, sol)
        if not motion.ok:
            return None, motion.reason, sol, geo

    uv_T, cov_uv = (sol.uv_T, sol.cov) if motion is None else (motion.uv_T, motion.cov[:2, :2])
    if direction_sd_rad(uv_T, cov_uv) > math.radians(cfg.max_direction_sd_deg):
        return None, "low_parallax", sol, geo
    Tx, Ty, Tz = T_c
    z_pred = np.array([Tx / Tz, Ty / Tz])  # eq. 10
    M = np.array([[1.0 / Tz, 0.0, -Tx / Tz**2], [0.0, 1.0 / Tz, -Ty / Tz**2]])  # eq. 17
    MC = M @ geo.C_n_c1
    lever = np.asarray(cfg.lever_arm_b_m, float)
    H = np.zeros((2, n_state))
    H[:, POS] = MC
    H[:, VEL] = -dt_back * MC
    H[:, ATT] = MC @ skew(cur.C_b_n @ lever)
    H[:, CPOS] = -MC
    # eq. 22's attitude term, −M C_b^c C_n^b [T^n×], plus the keyframe lever arm term.
    H[:, CATT] = -MC @ (skew(T_n) + skew(key.C_b_n @ lever))
    # The filter's R_c is off by δθ = C_n^c1 (φ1 − φ2): R̂_c = (I + [δθ×]) R_c.
    if motion is None:
        # Paper method: R_c taken as given; its error moves the measured direction by J_rot δθ.
        JC = sol.J_rot @ geo.C_n_c1
        H[:, ATT] += JC
        H[:, CATT] -= JC
        y = z_pred - sol.uv_T  # eq. 11
        return Measurement("vision", frame.time_s, y, H, sol.cov), "ok", sol, geo
    # Joint solution: the direction no longer depends on R̂_c, and θ measures −δθ.
    H_rot = np.zeros((3, n_state))
    H_rot[:, CATT] = geo.C_n_c1
    H_rot[:, ATT] = -geo.C_n_c1
    y = np.concatenate([z_pred - motion.uv_T, -motion.theta])
    return Measurement("vision", frame.time_s, y, np.vstack([H, H_rot]), motion.cov), "ok", sol, geo
