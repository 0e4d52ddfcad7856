"""IMU, GPS and camera error models driven by :class:`sitl.trajectory.Truth`.

Sampling epochs are integer microseconds (k·10⁶/rate rounded), converted to float seconds only in the records,
so IMU, GPS and camera epochs coincide exactly whenever the rates divide each other.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from companion.nav import earth
from companion.nav.earth import G0_MPS2
from companion.nav.rotation import C_B_C_NOSE
from companion.nav.types import GpsFix, ImuSample, TrackFrame

from . import geo
from .trajectory import Truth, TruthSamples

Arr = NDArray[np.float64]
Tuple3 = tuple[float, float, float]


def epochs_us(rate_hz: float, t_start_s: float, t_end_s: float, include_start: bool = True) -> NDArray[np.int64]:
    """Integer-µs epochs round(j·10⁶/rate) inside [t_start, t_end] (or (t_start, t_end])."""
    eps = 1e-9  # so that an epoch equal to a bound given as a float is not lost to round-off
    j0 = int(np.ceil(t_start_s * rate_hz - eps)) if include_start else int(np.floor(t_start_s * rate_hz + eps)) + 1
    j1 = int(np.floor(t_end_s * rate_hz + eps))
    return np.round(np.arange(j0, j1 + 1, dtype=np.int64) * (1e6 / rate_hz)).astype(np.int64)


@dataclass
class ImuErrorModel:
    """Constant (or random-walk) bias plus white noise per sample, on rates [rad/s] and specific force [m/s²]."""

    rate_hz: float = 100.0
    gyro_bias_rps: Tuple3 | None = None  # None: drawn N(0, sigma²) per axis
    gyro_bias_sigma_rps: float = 0.001
    gyro_noise_rps: float = 0.01
    accel_bias_mps2: Tuple3 | None = None
    accel_bias_sigma_mps2: float = G0_MPS2 / 1000.0
    accel_noise_mps2: float = G0_MPS2 / 10000.0
    gyro_bias_rw_rps_per_sqrt_s: float = 0.0
    accel_bias_rw_mps2_per_sqrt_s: float = 0.0


def imu_model_fields(profile_name: str, rate_hz: float) -> dict[str, float]:
    """The :class:`ImuErrorModel` fields that fly the named profile of companion/nav/imu_profiles.py at ``rate_hz``:
    per-sample σ = density·√rate, the bias random walks, and biases drawn with the profile's initial σ."""
    from companion.nav.imu_profiles import profile

    p = profile(profile_name)
    return {
        "gyro_noise_rps": p.gyro_noise_rps_per_sqrt_hz * rate_hz**0.5,
        "accel_noise_mps2": p.accel_noise_mps2_per_sqrt_hz * rate_hz**0.5,
        "gyro_bias_sigma_rps": p.gyro_bias_sigma_rps,
        "accel_bias_sigma_mps2": p.accel_bias_sigma_mps2,
        "gyro_bias_rw_rps_per_sqrt_s": p.gyro_bias_rw_rps_per_sqrt_s,
        "accel_bias_rw_mps2_per_sqrt_s": p.accel_bias_rw_mps2_per_sqrt_s,
    }


class ImuSim:
    """An integrating IMU: ideal increments from the truth plus the error model."""

    def __init__(self, model: ImuErrorModel, rng: np.random.Generator) -> None:
        self.model, self.rng = model, rng
        # Always draw both biases so the noise stream does not depend on which biases are fixed.
        bg = rng.normal(0.0, model.gyro_bias_sigma_rps, 3)
        ba = rng.normal(0.0, model.accel_bias_sigma_mps2, 3)
        self.gyro_bias_rps: Arr = bg if model.gyro_bias_rps is None else np.array(model.gyro_bias_rps, float)
        self.accel_bias_mps2: Arr = ba if model.accel_bias_mps2 is None else np.array(model.accel_bias_mps2, float)

    def _bias_path(self, bias: Arr, rw: float, dt: Arr) -> tuple[Arr, Arr]:
        steps = self.rng.normal(0.0, 1.0, (len(dt), 3)) * (rw * np.sqrt(dt))[:, None]
        path = bias + np.cumsum(steps, axis=0)
        return path, (path[-1] if len(dt) else bias)

    def corrupt(self, dtheta: Arr, dvel: Arr, dt: float | Arr) -> tuple[Arr, Arr]:
        """Add (bias + noise)·dt to N increments; the bias of sample k includes its random-walk step."""
        n, m = len(dtheta), self.model
        dt = np.broadcast_to(np.asarray(dt, float), (n,))
        ng = self.rng.normal(0.0, m.gyro_noise_rps, (n, 3))
        na = self.rng.normal(0.0, m.accel_noise_mps2, (n, 3))
        bg, self.gyro_bias_rps = self._bias_path(self.gyro_bias_rps, m.gyro_bias_rw_rps_per_sqrt_s, dt)
        ba, self.accel_bias_mps2 = self._bias_path(self.accel_bias_mps2, m.accel_bias_rw_mps2_per_sqrt_s, dt)
        return dtheta + (bg + ng) * dt[:, None], dvel + (ba + na) * dt[:, None]

    def iter_samples(
        self, truth: Truth, t_start_s: float, t_end_s: float, chunk_s: float = 10.0
    ) -> Iterator[ImuSample]:
        """Samples ending at t_k = k/rate in (t_start, t_end], computed in chunks to bound memory."""
        t_us = epochs_us(self.model.rate_hz, t_start_s, t_end_s, include_start=False)
        t_us = np.concatenate([[round(t_start_s * 1e6)], t_us]) if len(t_us) else t_us
        n = max(1, int(chunk_s * self.model.rate_hz))
        for i in range(0, max(len(t_us) - 1, 0), n):
            ts = t_us[i : i + n + 1] / 1e6
            t0, t1 = ts[:-1], ts[1:]
            dt = np.diff(t_us[i : i + n + 1]) / 1e6
            dth, dv = self.corrupt(*truth.imu_increments(t0, t1), dt)
            for tk, dtk, a, b in zip(t1.tolist(), dt.tolist(), dth, dv, strict=True):
                yield ImuSample(tk, dtk, a, b)

    def samples(self, truth: Truth, t_start_s: float, t_end_s: float) -> list[ImuSample]:
        """All samples in (t_start, t_end]; the first covers [t_start, t_1]."""
        return list(self.iter_samples(truth, t_start_s, t_end_s))


@dataclass
class GpsModel:
    """White position/velocity noise at the antenna; the receiver reports the σ if ``report_accuracy``."""

    rate_hz: float = 1.0
    sigma_ne_m: float = 3.7
    sigma_d_m: float = 1.0
    sigma_vel_mps: float = 0.1
    latency_s: float = 0.0
    lever_arm_b_m: Tuple3 = (0.0, 0.0, 0.0)
    report_accuracy: bool = True
    vertical_velocity: bool = True


class GpsSim:
    """GPS fixes of the antenna at t_j = j/rate, arriving ``latency_s`` later."""

    def __init__(self, model: GpsModel, rng: np.random.Generator) -> None:
        self.model, self.rng = model, rng

    def fixes(self, truth: Truth, t_start_s: float, t_end_s: float) -> list[tuple[float, GpsFix]]:
        """(arrival_time_s, fix) for every epoch in [t_start, t_end]."""
        m = self.model
        t = epochs_us(m.rate_hz, t_start_s, t_end_s) / 1e6
        s = truth.state(t)
        lever = np.array(m.lever_arm_b_m, float)
        n = len(t)
        dp = self.rng.normal(0.0, 1.0, (n, 3)) * np.array([m.sigma_ne_m, m.sigma_ne_m, m.sigma_d_m])
        dv = self.rng.normal(0.0, m.sigma_vel_mps, (n, 3))
        lat, lon, alt = geo.displace(s.lat_rad, s.lon_rad, s.alt_m, s.C_b_n @ lever + dp)
        # Antenna velocity over the Earth: ω_eb^b × l (ω_eb = ω_ib − ω_ie; ω_en adds ~1e-6 rad/s to ω_nb).
        w_eb = s.omega_ib_b_rps - np.einsum("nji,nj->ni", s.C_b_n, geo.earth_rate_n(s.lat_rad))
        vel = s.vel_n_mps + np.einsum("nij,nj->ni", s.C_b_n, np.cross(w_eb, lever)) + dv
        if not m.vertical_velocity:
            vel[:, 2] = np.nan
        acc = (m.sigma_ne_m, m.sigma_d_m, m.sigma_vel_mps) if m.report_accuracy else (None, None, None)
        h_acc, v_acc, vel_acc = acc
        return [
            (tj + m.latency_s, GpsFix(tj, la, lo, al, vel[j], 3, h_acc, v_acc, vel_acc, num_sats=12))
            for j, (tj, la, lo, al) in enumerate(zip(t.tolist(), lat.tolist(), lon.tolist(), alt.tolist(), strict=True))
        ]


@dataclass
class CameraModel:
    """Undistorted pinhole camera; features are landmark projections with pixel noise."""

    rate_hz: float = 10.0
    width_px: int = 640
    height_px: int = 480
    hfov_deg: float = 40.0
    C_b_c: Arr = field(default_factory=lambda: C_B_C_NOSE.copy())
    lever_arm_b_m: Tuple3 = (0.3, 0.0, 0.0)
    pixel_sigma: float = 2.0
    max_range_m: float = 300.0
    outlier_fraction: float = 0.0
    max_track_frames: int | None = None

    @property
    def fx_px(self) -> float:
        return 0.5 * self.width_px / float(np.tan(np.deg2rad(0.5 * self.hfov_deg)))

    @property
    def fy_px(self) -> float:
        return self.fx_px

    @property
    def cx_px(self) -> float:
        return 0.5 * self.width_px

    @property
    def cy_px(self) -> float:
        return 0.5 * self.height_px


def camera_points(state: TruthSamples, landmarks_ecef: Arr, model: CameraModel) -> Arr:
    """Landmarks in the camera frame, (M, 3), at the first epoch of ``state``."""
    lat, lon, alt = float(state.lat_rad[0]), float(state.lon_rad[0]), float(state.alt_m[0])
    C_b_n, C_n_e = state.C_b_n[0], earth.C_n_e(lat, lon)
    p_cam = earth.geodetic_to_ecef(lat, lon, alt) + C_n_e @ C_b_n @ np.array(model.lever_arm_b_m, float)
    return (np.asarray(landmarks_ecef) - p_cam) @ (model.C_b_c @ C_b_n.T @ C_n_e.T).T


def project(state: TruthSamples, landmarks_ecef: Arr, model: CameraModel) -> tuple[NDArray[np.int64], Arr]:
    """Indices of the visible landmarks and their noiseless normalized coordinates (N, 2)."""
    x = camera_points(state, landmarks_ecef, model)
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = x[:, :2] / z[:, None]
    px, py = model.fx_px * uv[:, 0] + model.cx_px, model.fy_px * uv[:, 1] + model.cy_px
    ok = (z > 1.0) & (np.linalg.norm(x, axis=1) <= model.max_range_m)
    ok &= (px >= 0) & (px < model.width_px) & (py >= 0) & (py < model.height_px)
    idx = np.flatnonzero(ok).astype(np.int64)
    return idx, uv[idx]


class CameraSim:
    """Feature tracks of fixed landmarks; ids are landmark indices (new ones when a track is lost)."""

    def __init__(self, model: CameraModel, landmarks_ecef: Arr, rng: np.random.Generator) -> None:
        self.model, self.rng = model, rng
        self.landmarks_ecef = np.asarray(landmarks_ecef, float).reshape(-1, 3)
        m = len(self.landmarks_ecef)
        # Range pre-selection keeps a frame O(visible) on long flights with many landmarks.
        self._tree = cKDTree(self.landmarks_ecef) if m else None
        self._last = np.full(m, -2, np.int64)  # frame counter when last seen
        self._run = np.zeros(m, np.int64)  # consecutive frames seen in the current track
        self._gen = np.full(m, -1, np.int64)  # track generation: id = index + M·generation
        self._count = 0

    def project(self, state: TruthSamples) -> tuple[NDArray[np.int64], Arr]:
        """Visible landmark indices and noiseless normalized coordinates at ``state`` (one epoch)."""
        if self._tree is None:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        lat, lon, alt = float(state.lat_rad[0]), float(state.lon_rad[0]), float(state.alt_m[0])
        radius = self.model.max_range_m + float(np.linalg.norm(self.model.lever_arm_b_m)) + 1.0
        near = np.sort(np.array(self._tree.query_ball_point(earth.geodetic_to_ecef(lat, lon, alt), radius), np.int64))
        idx, uv = project(state, self.landmarks_ecef[near], self.model)
        return near[idx], uv

    def frame(self, state: TruthSamples, seq: int) -> TrackFrame:
        """The frame at ``state`` (one epoch); call in time order, the track bookkeeping is stateful."""
        m, rng = self.model, self.rng
        idx, uv = self.project(state)
        n = len(idx)
        f, c = np.array([m.fx_px, m.fy_px]), np.array([m.cx_px, m.cy_px])
        px = uv * f + c + rng.normal(0.0, m.pixel_sigma, (n, 2))
        n_out = round(m.outlier_fraction * n)
        if n_out:
            px[rng.choice(n, n_out, replace=False)] = rng.uniform(0.0, 1.0, (n_out, 2)) * [m.width_px, m.height_px]
        ids = idx.copy()
        if m.max_track_frames is not None:
            cont = self._last[idx] == self._count - 1
            run = np.where(cont, self._run[idx] + 1, 1)
            renew = ~cont | (run > m.max_track_frames)
            run[run > m.max_track_frames] = 1
            self._gen[idx] += renew
            self._run[idx], self._last[idx] = run, self._count
            ids = idx + len(self.landmarks_ecef) * self._gen[idx]
        self._count += 1
        return TrackFrame(float(state.t[0]), ids, (px - c) / f, m.pixel_sigma / m.fx_px, 0, seq)

    def frames(self, truth: Truth, t_start_s: float, t_end_s: float) -> list[TrackFrame]:
        """Frames at t_j = j/rate in [t_start, t_end], seq = j."""
        t_us = epochs_us(self.model.rate_hz, t_start_s, t_end_s)
        s = truth.state(t_us / 1e6)
        seq0 = round(t_us[0] * self.model.rate_hz / 1e6) if len(t_us) else 0
        return [self.frame(s.at(i), seq0 + i) for i in range(len(t_us))]


def make_landmarks(
    truth: Truth,
    rng: np.random.Generator,
    lateral_offset_m: float = 12.0,
    spacing_m: float = 50.0,
    heights_agl_m: tuple[float, ...] = tuple(range(20, 81, 6)),
    ahead_m: float = 400.0,
) -> Arr:
    """Two walls of points flanking the ground track (the paper's Fig. 5), (M, 3) ECEF.

    Columns every ``spacing_m`` along the track (extended ``ahead_m`` straight on beyond its end) at
    ±``lateral_offset_m`` across the local course, points at the trajectory's ground + ``heights_agl_m``,
    each jittered uniformly by ±1 m per axis. Ordered along the track, so ids grow along the path.
    """
    tr = truth.traj
    t = np.linspace(0.0, tr.duration_s, int(tr.duration_s * 20) + 2)
    v = truth.state(t).vel_n_mps
    vh = np.hypot(v[:, 0], v[:, 1])
    arc = np.concatenate([[0.0], np.cumsum(0.5 * (vh[1:] + vh[:-1]) * np.diff(t))])
    s = truth.state(np.interp(np.arange(0.0, arc[-1], spacing_m), arc, t))
    chi = np.arctan2(s.vel_n_mps[:, 1], s.vel_n_mps[:, 0])
    # Straight extension along the final course.
    d = np.arange(spacing_m, arc[-1] % spacing_m + ahead_m + 1e-9, spacing_m)
    dn = np.stack([np.cos(chi[-1]) * d, np.sin(chi[-1]) * d, np.zeros_like(d)], axis=-1)
    lat_e, lon_e, _ = geo.displace(np.full(len(d), s.lat_rad[-1]), np.full(len(d), s.lon_rad[-1]), 0.0 * d, dn)
    lat, lon = np.concatenate([s.lat_rad, lat_e]), np.concatenate([s.lon_rad, lon_e])
    chi = np.concatenate([chi, np.full(len(d), chi[-1])])
    side = np.array([-1.0, 1.0]) * lateral_offset_m
    heights = np.asarray(heights_agl_m, float)
    P, S, H = len(lat), len(side), len(heights)
    across = np.stack([-np.sin(chi), np.cos(chi), np.zeros_like(chi)], -1)  # unit vector to the right
    dr = across[:, None, None, :] * side[None, :, None, None] + np.zeros((P, S, H, 3))
    dr[..., 2] = -heights[None, None, :]
    dr += rng.uniform(-1.0, 1.0, dr.shape)
    ground = tr.ground_alt_m
    b = np.broadcast_to
    la, lo, al = geo.displace(b(lat[:, None, None], (P, S, H)), b(lon[:, None, None], (P, S, H)), ground, dr)
    return geo.geodetic_to_ecef(la, lo, al).reshape(-1, 3)


def make_landmark_field(
    truth: Truth,
    rng: np.random.Generator,
    spacing_m: float = 25.0,
    heights_agl_m: tuple[float, ...] = tuple(range(2, 63, 6)),
    margin_m: float = 150.0,
    clearance_m: float = 8.0,
) -> Arr:
    """Columns of points on a square grid over the flight area, (M, 3) ECEF: for a multirotor, which hovers,
    spins and flies sideways, so a camera facing any way sees landmarks (walls along the track would not do).

    The grid spans the horizontal extent of the flight plus ``margin_m`` on every side, every ``spacing_m``,
    offset by half a spacing; columns closer than ``clearance_m`` to the ground track are left out (the vehicle
    does not fly through them); points at ground + ``heights_agl_m``, jittered ±1 m per axis. Ordered column by
    column, each column's points consecutive (as :func:`make_landmarks`, which ``sitl.render`` relies on).
    """
    tr = truth.traj
    s = truth.state(np.linspace(0.0, tr.duration_s, int(tr.duration_s * 10) + 2))  # ≤ 0.6 m apart
    ned = np.stack([earth.geodetic_to_ned(la, lo, al, tr.lat0_rad, tr.lon0_rad, tr.alt0_m)
                    for la, lo, al in zip(s.lat_rad, s.lon_rad, s.alt_m, strict=True)])  # fmt: skip
    lo_ne, hi_ne = ned[:, :2].min(0) - margin_m, ned[:, :2].max(0) + margin_m
    half = 0.5 * spacing_m
    n_ax = np.arange(np.floor(lo_ne[0] / spacing_m), np.ceil(hi_ne[0] / spacing_m) + 1) * spacing_m + half
    e_ax = np.arange(np.floor(lo_ne[1] / spacing_m), np.ceil(hi_ne[1] / spacing_m) + 1) * spacing_m + half
    cols = np.stack(np.meshgrid(n_ax, e_ax, indexing="ij"), -1).reshape(-1, 2)
    cols = cols[cKDTree(ned[:, :2]).query(cols)[0] >= clearance_m]
    heights = np.asarray(heights_agl_m, float)
    C, H = len(cols), len(heights)
    dr = np.zeros((C, H, 3))
    dr[..., :2] = cols[:, None, :]
    dr[..., 2] = -heights[None, :]
    dr += rng.uniform(-1.0, 1.0, dr.shape)
    la, lo, al = geo.displace(np.full((C, H), tr.lat0_rad), np.full((C, H), tr.lon0_rad), tr.ground_alt_m, dr)
    return geo.geodetic_to_ecef(la, lo, al).reshape(-1, 3)
