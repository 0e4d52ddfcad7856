"""The vision control: which frames are cloned, which pairs are measured and fused, and which clones are
marginalized (the measurement functions, ``(y, H, R)``, are :mod:`companion.nav.vision`'s).

Two modes (``VisionConfig.mode``). "pair", the paper's: one keyframe clone at a time, fused once the baseline
is near its target, then a fresh keyframe, so that no two fused measurements share a frame's pixel noise.
"window": a sliding window of clones (stochastic cloning, as an MSCKF keeps several past camera poses), and
every frame's tracks used exactly once: frames alternate between being cloned into the window and being
paired with the clone whose baseline is nearest the target, which is then marginalized with any older ones.
Each fused measurement thus holds the pixel noise of two frames that no other measurement holds: the
epipolar pair eliminates the landmarks, so the measurements' errors are independent given the state, and the
correlations between them through the clones' poses are the filter's own (the clones are in the state). The
window keeps about target baseline / (2 × distance per frame) clones, and a measurement per two frames where
the paper's mode has one per target baseline.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from . import earth
from .config import HeadingConfig, VisionConfig
from .epipolar import EpipolarSolution, solve_translation
from .gps import Measurement
from .state import CPOS, HEADING, POS
from .types import AidReason, AidStatus, NavState, TrackFrame
from .vision import VisionGeometry, predict_geometry, vision_measurement

Array = NDArray[np.float64]

class VisionAid:
    """The vision control around :func:`vision_measurement` in either mode (see the module docstring), and the
    heading alignment while the heading is unknown (:meth:`align_heading`, keyframe pairs in clone slot 0)."""

    def __init__(self, cfg: VisionConfig) -> None:
        self.cfg = cfg
        self.key_frame: TrackFrame | None = None
        self._last_frame_t: float | None = None
        self._gated_since: float | None = None
        self._n_gated = 0
        self.window: list[tuple[int, TrackFrame]] = []  # (clone slot, its frame), oldest first
        self._clone_next = True  # the window's next frame is cloned (else paired)

    def reset(self) -> None:
        self.key_frame = None
        self._last_frame_t = None
        self._gated_since, self._n_gated = None, 0
        self.window = []
        self._clone_next = True

    def _delay(self, filt, frame: TrackFrame) -> float | AidStatus:
        """How long ago the frame was taken (≥ 0), or the verdict on a frame too old or from the future."""
        dt_back = filt.time_s - frame.time_s
        if dt_back < -1e-9 or dt_back > self.cfg.max_delay_s:
            return AidStatus("vision", frame.time_s, False, "stale" if dt_back > 0 else "future")
        return max(dt_back, 0.0)

    def take(self, filt, frame: TrackFrame, heading_unknown: bool, heading: HeadingConfig, heading_sd_rad: float
             ) -> AidStatus:  # fmt: skip
        """One frame's one status record: while the heading is unknown, the alignment (or "heading_unknown" with
        heading.from_vision off; "heading_aligned" carries the heading for the caller to set), else the update
        (``heading_sd_rad``: the heading's 1σ after a gate timeout)."""
        if not heading_unknown:
            return self.on_frame(filt, frame, heading_sd_rad)
        if not heading.from_vision:
            return AidStatus("vision", frame.time_s, False, "heading_unknown")
        return self.align_heading(filt, frame)

    def on_frame(self, filt, frame: TrackFrame, heading_sd_rad: float = 0.2) -> AidStatus:  # filt: ErrorStateFilter
        """One frame while the heading is known: its one status record (cloned, waiting, fused or why not)."""
        dt_back = self._delay(filt, frame)
        if isinstance(dt_back, AidStatus):
            return dt_back
        if self.cfg.mode == "window":
            return self._window_frame(filt, frame, dt_back, heading_sd_rad)
        return self._pair_frame(filt, frame, dt_back, heading_sd_rad)

    def _pair_frame(self, filt, frame: TrackFrame, dt_back: float, heading_sd_rad: float) -> AidStatus:
        cfg = self.cfg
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
        self._gate_watch(filt, status, heading_sd_rad)  # (the clone goes below)
        # Next frame starts a fresh keyframe (no shared pixel noise between fused pairs).
        self.key_frame = None
        filt.drop_clone()
        return status

    def _gate_watch(self, filt, status: AidStatus, heading_sd_rad: float) -> None:
        """Count gated attempts; after gate_timeout_s of them (at least 3, none fused) the heading, not the
        camera, is the likely culprit: its uncertainty is reset to ``heading_sd_rad``."""
        if status.fused:
            self._gated_since, self._n_gated = None, 0
        elif status.reason == "gated":
            self._n_gated += 1
            if self._gated_since is None:
                self._gated_since = status.time_s
            elif status.time_s - self._gated_since > self.cfg.gate_timeout_s and self._n_gated >= 3:
                filt.forget([HEADING], heading_sd_rad)
                self._gated_since, self._n_gated = None, 0
                status.extra["heading_reset"] = 1.0

    # -- the sliding window --------------------------------------------------------------------------------
    def _window_frame(self, filt, frame: TrackFrame, dt_back: float, heading_sd_rad: float) -> AidStatus:
        cfg = self.cfg
        # Clones marginalized elsewhere (a heading reset, vision switched off) leave the window.
        self.window = [(k, fr) for k, fr in self.window if filt.clones[k] is not None]
        clone_now = self._clone_next or not self.window
        self._clone_next = not clone_now
        if clone_now:
            return self._window_clone(filt, frame, dt_back)
        cur = filt.state_at(dt_back)
        base = [_baseline(cur, filt.clones[k]) for k, _ in self.window]
        oldest = self.window[0][1]
        age = frame.time_s - oldest.time_s
        # The clone whose baseline is nearest the target; waiting while the oldest one's, two frames on (the next
        # frame that pairs), is nearer still.
        j = int(np.argmin([abs(b - cfg.target_baseline_m) for b in base]))
        step = 2.0 * base[0] / age * (frame.time_s - self._last_frame_t) if age > 0 and self._last_frame_t else 0.0
        self._last_frame_t = frame.time_s
        n_common = len(np.intersect1d(oldest.ids, frame.ids, assume_unique=True))
        nearer_later = abs(base[0] + step - cfg.target_baseline_m) < abs(base[j] - cfg.target_baseline_m)
        if nearer_later and age < cfg.max_interval_s and n_common >= 2 * cfg.min_tracks:
            return AidStatus("vision", frame.time_s, False, "waiting_baseline", extra={"baseline_m": base[0]})
        slot, key = self.window[j]
        extra = {"baseline_m": base[j], "window": float(len(self.window)), "key_time_s": key.time_s}
        # The chosen clone is used once; older ones would only pair at longer baselines than the target.
        for k, _ in self.window[:j]:
            filt.drop_clone(k)
        self.window = self.window[j + 1 :]
        if base[j] > cfg.max_baseline_m:
            filt.drop_clone(slot)
            return AidStatus("vision", frame.time_s, False, "long_baseline", extra=extra)
        rng = np.random.default_rng((key.seq * 1_000_003 + frame.seq) & 0xFFFFFFFF)
        n = filt.n_state
        meas, reason, sol, _ = vision_measurement(filt.clones[slot], cur, key, frame, dt_back, cfg, rng, slot, n)
        if sol is not None:
            extra["inliers"] = float(sol.inliers.sum())
        if meas is None:
            filt.drop_clone(slot)
            return AidStatus("vision", frame.time_s, False, reason, extra=extra)

        def relinearize(cur_i: NavState, key_i: NavState | None) -> Measurement | None:
            if key_i is None:
                return None
            cur_f = filt.state_at(dt_back, cur_i)
            m_i, _, _, _ = vision_measurement(key_i, cur_f, key, frame, dt_back, cfg, np.random.default_rng(0), slot, n)
            return m_i

        status = filt.fuse(meas, cfg.gate_prob, relinearize, cfg.iterations, slot)
        status.extra.update(extra)
        filt.drop_clone(slot)
        self._gate_watch(filt, status, heading_sd_rad)
        if status.extra.get("heading_reset"):  # the clones hold the old heading, as confidently: start again
            filt.drop_clone()
            self.window = []
        return status

    def _window_clone(self, filt, frame: TrackFrame, dt_back: float) -> AidStatus:
        """Clone the frame into a free slot (the oldest clone marginalized when the window is full)."""
        self._last_frame_t = frame.time_s
        if len(frame.ids) < self.cfg.min_tracks:
            return AidStatus("vision", frame.time_s, False, "too_few_tracks")
        used = {k for k, _ in self.window}
        free = [k for k in range(len(filt.clones)) if k not in used]
        if not free:
            free = [self.window.pop(0)[0]]
            filt.drop_clone(free[0])
        filt.clone(dt_back, free[0])
        self.window.append((free[0], frame))
        return AidStatus("vision", frame.time_s, False, "keyframe", extra={"window": float(len(self.window))})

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


def _baseline(cur: NavState, key: NavState | None) -> float:
    """Distance between two nominal states [m]."""
    assert key is not None
    return float(np.linalg.norm(earth.ned_offset(cur.lat_rad, cur.lon_rad, cur.alt_m, key.lat_rad, key.lon_rad,
                                                 key.alt_m)))  # fmt: skip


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
