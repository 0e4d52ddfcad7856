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
from .state import ATT, CATT, CPOS, HEADING, N_STATE, POS, VEL
from .types import AidReason, AidStatus, NavState, SolutionReason, TrackFrame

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


def vision_measurement(
    key: NavState,
    cur: NavState,
    key_frame: TrackFrame,
    frame: TrackFrame,
    dt_back: float,
    cfg: VisionConfig,
    rng: np.random.Generator,
) -> tuple[Measurement | None, SolutionReason, EpipolarSolution | None, VisionGeometry]:
    """(y, H, R) of the translation-direction measurement, or None and the reason it is refused.

    ``key`` is the clone's nominal state at the keyframe time, ``cur`` the nominal state at the frame time
    (``dt_back`` before the filter's current time, which sets the velocity column of H).
    """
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

    Tx, Ty, Tz = T_c
    z_pred = np.array([Tx / Tz, Ty / Tz])  # eq. 10
    M = np.array([[1.0 / Tz, 0.0, -Tx / Tz**2], [0.0, 1.0 / Tz, -Ty / Tz**2]])  # eq. 17
    MC = M @ geo.C_n_c1
    lever = np.asarray(cfg.lever_arm_b_m, float)
    H = np.zeros((2, N_STATE))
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
    H_rot = np.zeros((3, N_STATE))
    H_rot[:, CATT] = geo.C_n_c1
    H_rot[:, ATT] = -geo.C_n_c1
    y = np.concatenate([z_pred - motion.uv_T, -motion.theta])
    return Measurement("vision", frame.time_s, y, np.vstack([H, H_rot]), motion.cov), "ok", sol, geo


class VisionAid:
    """Keyframe logic around :func:`vision_measurement`: clone at a keyframe, fuse once the baseline is long
    enough, then start a new keyframe at the next frame so that no two fused measurements share a frame's
    pixel noise."""

    def __init__(self, cfg: VisionConfig) -> None:
        self.cfg = cfg
        self.key_frame: TrackFrame | None = None
        self._last_frame_t: float | None = None
        self._gated_since: float | None = None
        self._n_gated = 0

    def reset(self) -> None:
        self.key_frame = None
        self._last_frame_t = None
        self._gated_since, self._n_gated = None, 0

    def _delay(self, filt, frame: TrackFrame) -> float | AidStatus:
        """How long ago the frame was taken (≥ 0), or the verdict on a frame too old or from the future."""
        dt_back = filt.time_s - frame.time_s
        if dt_back < -1e-9 or dt_back > self.cfg.max_delay_s:
            return AidStatus("vision", frame.time_s, False, "stale" if dt_back > 0 else "future")
        return max(dt_back, 0.0)

    def on_frame(self, filt, frame: TrackFrame, heading_sd_rad: float = 0.2) -> AidStatus:  # filt: ErrorStateFilter
        cfg = self.cfg
        dt_back = self._delay(filt, frame)
        if isinstance(dt_back, AidStatus):
            return dt_back
        key = self.key_frame
        last_t, self._last_frame_t = self._last_frame_t, frame.time_s
        if key is None or filt.clone_nav is None:
            return self._new_key(filt, frame, dt_back, "keyframe")
        cur = filt.state_at(dt_back)
        baseline = float(
            np.linalg.norm(
                earth.ned_offset(
                    cur.lat_rad,
                    cur.lon_rad,
                    cur.alt_m,
                    filt.clone_nav.lat_rad,
                    filt.clone_nav.lon_rad,
                    filt.clone_nav.alt_m,
                )
            )
        )
        age = frame.time_s - key.time_s
        n_common = len(np.intersect1d(key.ids, frame.ids, assume_unique=True))
        # Fuse at the frame whose baseline is nearest the target: waiting iff the next frame (one more frame
        # interval at the mean rate since the keyframe) is nearer. A plain `baseline < target` decides on
        # millimetres whenever target/speed is a whole number of frame intervals (11 m at the paper's 11 m/s
        # and 10 Hz), so ms of arrival jitter, through dt_back, changed which frames paired live.
        step = baseline / age * (frame.time_s - last_t) if age > 0 and last_t is not None else 0.0
        near_enough = baseline + 0.5 * step >= cfg.target_baseline_m
        if not near_enough and age < cfg.max_interval_s and n_common >= 2 * cfg.min_tracks:
            return AidStatus("vision", frame.time_s, False, "waiting_baseline", extra={"baseline_m": baseline})
        rng = np.random.default_rng((key.seq * 1_000_003 + frame.seq) & 0xFFFFFFFF)
        meas, reason, sol, _ = vision_measurement(filt.clone_nav, cur, key, frame, dt_back, cfg, rng)
        extra = {"baseline_m": baseline, "tracks": float(n_common)}
        if sol is not None:
            extra["inliers"] = float(sol.inliers.sum())
            extra["parallax"] = sol.parallax
        if meas is None:
            status = AidStatus("vision", frame.time_s, False, reason, extra=extra)
            self._new_key(filt, frame, dt_back, reason)
            return status

        def relinearize(cur_i: NavState, key_i: NavState | None) -> Measurement | None:
            if key_i is None:
                return None
            m_i, _, _, _ = vision_measurement(
                key_i, filt.state_at(dt_back, cur_i), key, frame, dt_back, cfg, np.random.default_rng(0)
            )
            return m_i

        status = filt.fuse(meas, cfg.gate_prob, relinearize, cfg.iterations)
        status.extra.update(extra)
        if status.fused:
            self._gated_since, self._n_gated = None, 0
        elif status.reason == "gated":
            self._n_gated += 1
            if self._gated_since is None:
                self._gated_since = frame.time_s
            elif frame.time_s - self._gated_since > cfg.gate_timeout_s and self._n_gated >= 3:
                # Not one outlier: every attempt for gate_timeout_s rejected, none fused (the clone goes below).
                filt.forget([HEADING], heading_sd_rad)
                self._gated_since, self._n_gated = None, 0
                status.extra["heading_reset"] = 1.0
        # Next frame starts a fresh keyframe (no shared pixel noise between fused pairs).
        self.key_frame = None
        filt.drop_clone()
        return status

    def align_heading(self, filt, frame: TrackFrame) -> AidStatus:  # filt: ErrorStateFilter
        """While the heading is unknown: a keyframe pair's measured translation direction (camera axes, from the
        tracks and the gyro's rotation, neither needing the heading) against the GPS/INS displacement between the
        frames (nor that). Heading = the displacement's course minus the translation's azimuth in the level body
        frame: the paper's own measurement, solved for the heading instead of linearized about a guess. The
        verdict "heading_aligned" carries ``heading_rad`` and ``heading_sd_rad`` in ``extra``."""
        cfg = self.cfg
        dt_back = self._delay(filt, frame)
        if isinstance(dt_back, AidStatus):
            return dt_back
        key = self.key_frame
        self._last_frame_t = frame.time_s
        if key is None or filt.clone_nav is None:
            return self._new_key(filt, frame, dt_back, "keyframe")
        key_nav, cur = filt.clone_nav, filt.state_at(dt_back)
        geo = predict_geometry(key_nav, cur, cfg)
        T_n = geo.T_n1
        baseline = float(math.hypot(T_n[0], T_n[1]))
        age = frame.time_s - key.time_s
        _, i1, i2 = np.intersect1d(key.ids, frame.ids, assume_unique=True, return_indices=True)
        extra = {"baseline_m": baseline, "tracks": float(len(i1))}
        if baseline < cfg.target_baseline_m and age < cfg.max_interval_s and len(i1) >= 2 * cfg.min_tracks:
            return AidStatus("vision", frame.time_s, False, "waiting_baseline", extra=extra)
        reason: AidReason | None = None
        if baseline < cfg.min_baseline_m:
            reason = "low_baseline"
        elif len(i1) < cfg.min_tracks:
            reason = "too_few_tracks"
        heading = None
        if reason is None:
            rng = np.random.default_rng((key.seq * 1_000_003 + frame.seq) & 0xFFFFFFFF)
            sol = solve_translation(
                key.uv[i1], frame.uv[i2], geo.R_c, frame.sigma_norm * cfg.sigma_scale, rng,
                ransac_iters=cfg.ransac_iters, inlier_chi2=cfg.inlier_chi2, min_inliers=cfg.min_inliers,
                min_parallax=cfg.min_parallax, min_flow_sigmas=cfg.min_flow_sigmas,
            )  # fmt: skip
            if not sol.ok:
                reason = sol.reason
            else:
                extra["inliers"] = float(sol.inliers.sum())
                heading = _heading_from_pair(filt, key_nav, geo, key.uv[i1][sol.inliers], frame.uv[i2][sol.inliers],
                                             sol, cfg)  # fmt: skip
                if heading is None:
                    reason = "degenerate_geometry"
        self.key_frame = None
        filt.drop_clone()
        if reason is not None:
            status = AidStatus("vision", frame.time_s, False, reason, extra=extra)
            self._new_key(filt, frame, dt_back, reason)
            return status
        assert heading is not None
        extra["heading_rad"], extra["heading_sd_rad"] = heading
        return AidStatus("vision", frame.time_s, False, "heading_aligned", extra=extra)

    def _new_key(self, filt, frame: TrackFrame, dt_back: float, reason: AidReason) -> AidStatus:
        if len(frame.ids) < self.cfg.min_tracks:
            self.key_frame = None
            filt.drop_clone()
            return AidStatus("vision", frame.time_s, False, "too_few_tracks")
        filt.clone(dt_back)
        self.key_frame = frame
        return AidStatus("vision", frame.time_s, False, reason)


def _heading_from_pair(
    filt, key: NavState, geo: VisionGeometry, m1: Array, m2: Array, sol: EpipolarSolution, cfg: VisionConfig
) -> tuple[float, float] | None:
    """(heading now, 1σ) from a solved pair, or None when the translation is mostly vertical in the level frame.

    T = T_z [u_T, v_T, 1] fixes the direction up to its sign: the one that puts the landmarks in front of the
    keyframe camera (positive depth λ1 in λ1 m1 = λ2 R_c m2 + T) is taken. The translation in the keyframe's
    level body frame, C_tilt C_c^b t, has azimuth α; the displacement's course β; heading ψ = β − α.
    """
    t = np.array([sol.uv_T[0], sol.uv_T[1], 1.0])
    a1 = np.column_stack([m1, np.ones(len(m1))])
    b2 = np.column_stack([m2, np.ones(len(m2))]) @ geo.R_c.T
    # Per track, least squares [a1, −b2] [λ1, λ2]ᵀ = t by its 2×2 normal equations.
    n11, n12, n22 = np.sum(a1 * a1, 1), -np.sum(a1 * b2, 1), np.sum(b2 * b2, 1)
    r1, r2 = a1 @ t, -(b2 @ t)
    det = n11 * n22 - n12 * n12
    ok = det > 1e-12
    lam1 = (n22[ok] * r1[ok] - n12[ok] * r2[ok]) / det[ok]
    if len(lam1) == 0:
        return None
    if np.median(lam1) < 0.0:
        t = -t
    t_b = cfg.C_b_c.T @ (t / np.linalg.norm(t))
    C = key.C_b_n
    yaw_key = math.atan2(C[1, 0], C[0, 0])
    cy, sy = math.cos(yaw_key), math.sin(yaw_key)
    t_n = C @ t_b
    t_l = (cy * t_n[0] + sy * t_n[1], -sy * t_n[0] + cy * t_n[1])  # turned back by the (unknown) yaw: tilt only
    h = math.hypot(*t_l)
    T_n = geo.T_n1
    base = math.hypot(T_n[0], T_n[1])
    if h < 0.5 or base <= 0.0:
        return None
    alpha = math.atan2(t_l[1], t_l[0])
    beta = math.atan2(T_n[1], T_n[0])
    # That is the heading at the keyframe; the solution's now is turned by the same amount (the gyro's yaw since).
    Cn = filt.nav.C_b_n
    psi = (beta - alpha - yaw_key + math.atan2(Cn[1, 0], Cn[0, 0]) + math.pi) % (2.0 * math.pi) - math.pi
    # σ: the direction's (its uv covariance, largest axis, over its horizontal length) and the displacement's
    # course (the relative position of the two epochs across the baseline).
    sd_dir = math.sqrt(float(np.max(np.linalg.eigvalsh(sol.cov)))) / (h * float(np.linalg.norm(t)))
    P = filt.P
    D = P[POS, POS] + P[CPOS, CPOS] - P[POS, CPOS] - P[CPOS, POS]
    sd_course = math.sqrt(max(float(D[0, 0] + D[1, 1]), 0.0) / 2.0) / base
    return psi, math.hypot(sd_dir, sd_course)
