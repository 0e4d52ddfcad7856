"""Camera images rendered from truth: a textured ground plane, textured landmark columns, sky.

The pose math is that of :func:`sitl.sensors.camera_points` (camera at vehicle + C_b_n·lever, x_c = C_b_c ·
C_b_n^T · C_n_e^T · (X_e − p_cam_e)); the intrinsics are the scenario's :class:`~sitl.sensors.CameraModel`
(undistorted pinhole). Everything is drawn by homographies of world-fixed textures, so a scene point keeps
its texture from frame to frame and a tracker sees rigid motion:

- ground: the plane at the scenario's ground level, tangent below the vehicle, textured with a seeded periodic
  ortho texture (``ground_px``² texels of ``ground_res_m``, plate carrée fixed at the trajectory's origin, tiled
  beyond). Each pixel is warped once, from the mip level its footprint needs (the bands of constant level are
  lines parallel to the horizon, since 1/depth is affine in the pixel), so the far field is filtered, not aliased;
- columns: one 2 m × 2 m box per landmark column (the paper's Fig. 5 walls), from the ground to 2 m above its
  highest point, sides oriented along the wall, drawn far to near (painter's algorithm);
- landmark targets: a 2×2 checker centred on every landmark, facing along the wall, so the landmark points
  themselves are X-corners in the image;
- sky: bright, slightly darker toward the horizon; then seeded pixel noise, no blur.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.nav import earth

from . import geo
from .sensors import CameraModel
from .trajectory import TruthSamples

if TYPE_CHECKING:
    from .scenarios import Scenario

Arr = NDArray[np.float64]
U8 = NDArray[np.uint8]

SKY, GROUND = 0, 1  # ids in RenderGeometry.ids; faces and targets follow from 2
_NEAR_M = 0.5  # near clipping plane of the columns
_SHIFT = 4  # fractional bits of polygon vertices: 1/16 px
_COLUMN_HALF_M = 1.0
_TARGET_HALF_M = 0.6
_TARGET_SUPERSAMPLE, _TARGET_SUPERSAMPLE_M = 8, 150.0  # vertical supersampling of targets nearer than this
_WARP = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
# Ground seen at grazing angles: a pixel's footprint is 4–20× longer along the view than across it. Two sub-rows
# per row and mip levels one octave coarser than the geometric-mean footprint keep the along-view aliasing low
# (KLT error on the ground 0.08 px median instead of 0.13 on the paper flight) without blurring it across.
_GROUND_SUPERSAMPLE = 2
_GROUND_MIP_BIAS = 1.0  # octaves
_STRIP_SPAN_PX = 256.0  # ground strips: at most about this many columns per strip of a slanted band


@dataclass(frozen=True)
class Pose:
    """Camera pose and intrinsics of one frame: x_c = C_e_c @ (X_e − p_cam_e), pixel = K x_c / z."""

    K: Arr
    C_e_c: Arr
    p_cam_e: Arr
    lat_rad: float
    lon_rad: float

    @classmethod
    def from_truth(cls, state: TruthSamples, model: CameraModel) -> Pose:
        """The pose at the first epoch of ``state``, as :func:`sitl.sensors.camera_points` computes it."""
        lat, lon, alt = float(state.lat_rad[0]), float(state.lon_rad[0]), float(state.alt_m[0])
        C_b_n, C_n_e = state.C_b_n[0], earth.C_n_e(lat, lon)
        p_cam = earth.geodetic_to_ecef(lat, lon, alt) + C_n_e @ C_b_n @ np.array(model.lever_arm_b_m, float)
        K = np.array([[model.fx_px, 0.0, model.cx_px], [0.0, model.fy_px, model.cy_px], [0.0, 0.0, 1.0]])
        return cls(K, model.C_b_c @ C_b_n.T @ C_n_e.T, p_cam, lat, lon)

    def to_camera(self, X_e: Arr) -> Arr:
        return (np.asarray(X_e, float).reshape(-1, 3) - self.p_cam_e) @ self.C_e_c.T

    def project(self, X_e: Arr) -> tuple[Arr, Arr]:
        """Pixel coordinates (N, 2) and depths z_c (N,) of ECEF points."""
        x = self.to_camera(X_e)
        with np.errstate(divide="ignore", invalid="ignore"):
            px = x[:, :2] / x[:, 2:3] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        return px, x[:, 2]

    def rays_e(self, px: Arr) -> Arr:
        """Unit viewing rays in ECEF through pixels (N, 2)."""
        px = np.asarray(px, float).reshape(-1, 2)
        r_c = np.column_stack([(px - self.K[:2, 2]) / np.diag(self.K)[:2], np.ones(len(px))])
        r_e = r_c @ self.C_e_c  # C_e_c^T r_c, row-wise
        return r_e / np.linalg.norm(r_e, axis=1, keepdims=True)


@dataclass
class RenderGeometry:
    """What each pixel shows: ``ids`` (SKY, GROUND, or 2 + k for ``planes[k]``) and the planes as
    (point on it, unit normal) in ECEF; for tests and diagnostics (:meth:`Renderer.render` with geometry)."""

    pose: Pose
    ids: NDArray[np.int32]
    ground: tuple[Arr, Arr]
    planes: list[tuple[Arr, Arr]] = dataclasses.field(default_factory=list)

    def backproject(self, px: Arr) -> tuple[Arr, NDArray[np.int32]]:
        """The ECEF points (N, 3) seen at pixels (N, 2) (NaN for sky) and their ids, by ray–plane intersection
        with the surface of the pixel the point rounds to."""
        px = np.asarray(px, float).reshape(-1, 2)
        h, w = self.ids.shape
        col = np.clip(np.rint(px[:, 0]).astype(int), 0, w - 1)
        row = np.clip(np.rint(px[:, 1]).astype(int), 0, h - 1)
        ids = self.ids[row, col]
        rays, out = self.pose.rays_e(px), np.full((len(px), 3), np.nan)
        for i, k in enumerate(ids.tolist()):
            if k == SKY:
                continue
            p0, n = self.ground if k == GROUND else self.planes[k - 2]
            t = float(n @ (p0 - self.pose.p_cam_e)) / float(n @ rays[i])
            out[i] = self.pose.p_cam_e + t * rays[i]
        return out, ids


def _blocks(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, ...], weights: tuple[float, ...]
            ) -> NDArray[np.float32]:  # fmt: skip
    """Periodic multi-scale value noise of square cells (sizes must divide ``shape``): corners at every scale."""
    out = np.zeros(shape, np.float32)
    for cell, wgt in zip(cells, weights, strict=True):
        g = rng.uniform(-wgt, wgt, (shape[0] // cell, shape[1] // cell)).astype(np.float32)
        out += np.repeat(np.repeat(g, cell, axis=0), cell, axis=1)
    return out


def _to_u8(a: Arr, lo: float, hi: float) -> U8:
    a = (a - a.min()) / max(float(np.ptp(a)), 1e-12)
    return np.clip(lo + (hi - lo) * a, 0, 255).astype(np.uint8)


def _periodic_blur(img: Arr, sigma: float) -> Arr:
    """Gaussian blur that keeps a tile periodic (wrap border), as an anti-alias of the cell edges."""
    k = math.ceil(4 * sigma)  # OpenCV's filters have no wrap border: pad periodically, blur, crop
    out = cv2.GaussianBlur(np.pad(img, k, mode="wrap"), (0, 0), sigma)
    return out[k:-k, k:-k]


def _pyramid(tex: U8, levels: int) -> list[U8]:
    """Mip levels by exact 2×2 box averaging (keeps the tile periodic)."""
    out = [tex]
    for _ in range(levels - 1):
        t = out[-1]
        out.append(cv2.resize(t, (t.shape[1] // 2, t.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return out


def _mip_matrix(level: int) -> Arr:
    """Level-0 texel coordinates → level-L (texel centres of an exact 2^L box pyramid)."""
    s = 0.5**level
    return np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])


def _clip_near(x_c: Arr) -> Arr:
    """Clip a convex polygon (camera frame, (N, 3)) to z ≥ near (Sutherland–Hodgman, one plane)."""
    out = []
    n = len(x_c)
    for i in range(n):
        a, b = x_c[i], x_c[(i + 1) % n]
        ina, inb = a[2] >= _NEAR_M, b[2] >= _NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            out.append(a + (b - a) * ((_NEAR_M - a[2]) / (b[2] - a[2])))
    return np.array(out).reshape(-1, 3)


def _band_columns(wrow: Arr, lo: float, hi: float, v0: int, v1: int, width: int) -> tuple[int, int]:
    """Columns [u0, u1) where lo < w(u, v) ≤ hi for some row v in [v0, v1], w = wrow · (u, v, 1) affine."""
    a, b, c = (float(x) for x in wrow)
    if abs(a) < 1e-15:
        ws = (b * v0 + c, b * v1 + c)
        return (0, width) if max(ws) > lo and min(ws) <= hi else (0, 0)
    us = [(x - b * v - c) / a for v in (v0, v1) for x in (lo, hi)]
    u0 = max(math.floor(max(min(us), -1.0)) - 2, 0)  # 2 px of margin for the float32 masks
    u1 = min(math.ceil(min(max(us), width + 1.0)) + 3, width)
    return u0, u1


def _batch_shift(r0: NDArray[np.int64], c0: NDArray[np.int64]) -> Arr:
    """ROI pixel → image pixel, (N, 3, 3)."""
    S = np.tile(np.eye(3), (len(r0), 1, 1))
    S[:, 0, 2], S[:, 1, 2] = c0, r0
    return S


class Renderer:
    """Renders mono8 frames of a scenario's world; textures are built once from the seed."""

    def __init__(
        self,
        model: CameraModel,
        landmarks_ecef: Arr,
        points_per_column: int,
        ground_alt_m: float,
        origin_lat_lon_rad: tuple[float, float],
        seed: int,
        *,
        ground_px: int = 2048,
        ground_res_m: float = 0.5,
        column_res_m: float = 0.03,
        noise_sigma: float = 2.0,
        render_range_m: float = 300.0,
    ) -> None:
        self.model, self.ground_alt_m, self.seed = model, float(ground_alt_m), int(seed)
        self.noise_sigma, self.render_range_m = float(noise_sigma), float(render_range_m)
        self.lat0, self.lon0 = origin_lat_lon_rad
        self.size = (model.width_px, model.height_px)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x52454E44]))  # "REND": clear of sensor streams
        # Ground: fields (128 m), plots (32 m), bushes (8 m), clutter (2 m), grain; all periodic in the tile.
        g = _blocks(rng, (ground_px, ground_px), (256, 64, 16, 4, 1), (1.0, 0.8, 0.7, 0.5, 0.15))
        self.ground_res_m, self.ground_px = float(ground_res_m), ground_px
        self.ground_mips = _pyramid(_to_u8(_periodic_blur(g, 0.7), 25.0, 200.0), 6)
        self.column_res_m = float(column_res_m)
        lm = np.asarray(landmarks_ecef, float).reshape(-1, 3)
        self._build_columns(lm, points_per_column, rng)

    @classmethod
    def for_scenario(cls, scenario: Scenario, landmarks_ecef: Arr, seed: int, **kw: Any) -> Renderer:
        """The renderer of a scenario's world: its camera, landmark walls and ground level."""
        traj, per = scenario.trajectory, len(scenario.landmarks.heights_agl_m)
        ground = traj.ground_alt_m
        return cls(scenario.camera, landmarks_ecef, per, ground, (traj.lat0_rad, traj.lon0_rad), seed, **kw)

    # ---- world ----------------------------------------------------------------------------------------------
    def _build_columns(self, lm: Arr, per: int, rng: np.random.Generator) -> None:
        """Boxes around each group of ``per`` consecutive landmarks (make_landmarks order: along the track, two
        sides), oriented along the wall (the direction to the neighbouring columns of the same side), and the
        target quads of every landmark; all as arrays, so a frame transforms them in a few numpy calls."""
        n_col = len(lm) // per if per > 0 else 0
        pts = lm[: n_col * per].reshape(n_col, per, 3)
        base, up, fwd, height = np.zeros((n_col, 3)), np.zeros((n_col, 3)), np.zeros((n_col, 3)), np.zeros(n_col)
        for j, p in enumerate(pts.mean(axis=1)):
            lat, lon, _ = earth.ecef_to_geodetic(p)
            C = earth.C_n_e(lat, lon)
            up[j] = -C[:, 2]
            a, b = min(j + 2, n_col - 1), max(j - 2, 0)  # stride 2: the neighbours on the same side
            d = pts[a].mean(0) - pts[b].mean(0) if a != b else C[:, 0]
            d = d - (d @ up[j]) * up[j]
            fwd[j] = d / np.linalg.norm(d)
            base[j] = earth.geodetic_to_ecef(lat, lon, self.ground_alt_m)
            height[j] = float(np.max((pts[j] - base[j]) @ up[j])) + 2.0
        right = np.cross(fwd, up)  # horizontal, to the right of the wall direction
        s = _COLUMN_HALF_M
        # Base corners clockwise seen from above; side face k spans c[k] → c[k+1], so a1 × up points outward.
        c = np.stack([base - s * fwd - s * right, base - s * fwd + s * right, base + s * fwd + s * right,
                      base + s * fwd - s * right], axis=1)  # fmt: skip
        a1 = np.concatenate([(np.roll(c, -1, axis=1) - c) / (2 * s), right[:, None]], axis=1)  # (C, 5, 3)
        a2 = np.concatenate([np.repeat(up[:, None], 4, axis=1), fwd[:, None]], axis=1)
        origin = np.concatenate([c, (c[:, 0] + height[:, None] * up)[:, None]], axis=1)
        ext = np.stack([np.full((n_col, 5), 2 * s), np.concatenate([np.repeat(height[:, None], 4, 1),
                                                                    np.full((n_col, 1), 2 * s)], 1)], -1)  # fmt: skip
        self.f_origin, self.f_a1, self.f_a2, self.f_ext = origin, a1, a2, ext
        self.f_normal = np.cross(a1, a2)
        self.f_centre = origin + 0.5 * (a1 * ext[..., :1] + a2 * ext[..., 1:])
        self.f_corners = np.stack([origin, origin + a1 * ext[..., :1], origin + a1 * ext[..., :1] + a2 * ext[..., 1:],
                                   origin + a2 * ext[..., 1:]], axis=2)  # fmt: skip
        # Column texture: bold patchwork (1.9 m, 0.5 m, 0.12 m cells) of 3 cm texels, shared by all faces, each
        # face on its own window of it (inside the atlas, so that the window's edge is the face's edge).
        res = self.column_res_m
        th = 64 * math.ceil((float(height.max(initial=0.0)) / res + 128) / 64)
        tw = 256
        tex = _blocks(rng, (max(th, 4096), tw), (64, 16, 4), (1.0, 0.8, 0.6))
        self.column_mips = _pyramid(_to_u8(_periodic_blur(tex, 0.6), 10.0, 245.0), 6)
        th = self.column_mips[0].shape[0]
        span = ext / res  # texels (C, 5, 2)
        margin = 2.0 ** (len(self.column_mips) - 1) + 1.0  # one texel of the coarsest level on every side
        self.f_tex0 = np.floor(rng.uniform(0.0, 1.0, (n_col, 5, 2)) * ([tw, th] - span - 2 * margin)) + margin
        A = np.zeros((n_col, 5, 3, 3))
        A[..., 0, 0], A[..., 0, 2] = 1.0 / res, self.f_tex0[..., 0]
        A[..., 1, 1], A[..., 1, 2] = -1.0 / res, span[..., 1] + self.f_tex0[..., 1]
        A[..., 2, 2] = 1.0
        self.f_A = A  # face plane (s along a1, t along a2) → level-0 texel, top of the face at the top
        self.landmarks_ecef, self.col_points, self.col_fwd = lm, pts, fwd
        self.col_centre = base + 0.5 * height[:, None] * up
        self.col_radius = np.hypot(0.5 * height, s * 1.5)
        # Targets: the square, then its top-left and bottom-right quarters, around each landmark.
        offs = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1], [-1, 1], [0, 1], [0, 0], [-1, 0], [0, 0], [1, 0],
                         [1, -1], [0, -1]], float) * _TARGET_HALF_M  # fmt: skip
        self.t_world = (pts[:, :, None, :] + offs[None, None, :, 0:1] * right[:, None, None, :]
                        + offs[None, None, :, 1:2] * up[:, None, None, :])  # fmt: skip

    # ---- rendering ------------------------------------------------------------------------------------------
    def render(self, state: TruthSamples, seq: int, geometry: bool = False) -> tuple[U8, RenderGeometry | None]:
        """The frame at the first epoch of ``state``; ``seq`` seeds its pixel noise (same seed, state and seq →
        the same image). With ``geometry`` also what each pixel shows (slower)."""
        pose = Pose.from_truth(state, self.model)
        w, h = self.size
        img = np.zeros((h, w), np.uint8)
        geo_out = RenderGeometry(pose, np.full((h, w), SKY, np.int32), (np.zeros(3), np.zeros(3))) if geometry else None
        self._ground_and_sky(pose, img, geo_out)
        self._columns(pose, img, geo_out)
        if self.noise_sigma > 0:
            noise = np.empty((h, w), np.int16)
            # OpenCV's RNG (thread-local), seeded per frame so that the image does not depend on what was rendered
            # before; 3× faster than numpy's normal() on a full frame.
            cv2.setRNGSeed(int(np.random.SeedSequence([self.seed, 0x4E4F4953, seq]).generate_state(1)[0] >> 1))
            cv2.randn(noise, 0.0, self.noise_sigma)
            img = cv2.add(img, noise, dtype=cv2.CV_8U)
        return img, geo_out

    def _ground_and_sky(self, pose: Pose, img: U8, geo_out: RenderGeometry | None) -> None:
        w, h = self.size
        # Tangent plane at ground level below the vehicle, in the vehicle's NED axes (the vehicle's C_b_n frame).
        C_n_e = earth.C_n_e(pose.lat_rad, pose.lon_rad)
        nadir_e = earth.geodetic_to_ecef(pose.lat_rad, pose.lon_rad, self.ground_alt_m)
        p_n = C_n_e.T @ (pose.p_cam_e - nadir_e)
        C_n_c = pose.C_e_c @ C_n_e
        # Plane (north a, east b) → pixel: K [c1 c2 −C_n_c p] [a b 1].
        G = pose.K @ np.column_stack([C_n_c[:, 0], C_n_c[:, 1], -C_n_c @ p_n])
        Ginv = np.linalg.inv(G)  # G [a b 1] = z_c [u v 1], so row 2 of G⁻¹ · [u v 1] = 1/z_c
        # Plane → texels of a plate carrée fixed at the origin (north up), its origin reduced into the tile.
        g = self.ground_alt_m
        R_M0, R_N0 = geo.radii(self.lat0)
        R_M, R_N = geo.radii(pose.lat_rad)
        n0 = (pose.lat_rad - self.lat0) * (R_M0 + g)
        e0 = (pose.lon_rad - self.lon0) * (R_N0 + g) * math.cos(self.lat0)
        s_n = (R_M0 + g) / (R_M + g)
        s_e = (R_N0 + g) * math.cos(self.lat0) / ((R_N + g) * math.cos(pose.lat_rad))
        P, res = self.ground_px, self.ground_res_m
        T = np.array([[0.0, s_e / res, (e0 / res) % P], [-s_n / res, 0.0, (-n0 / res) % P], [0.0, 0.0, 1.0]])
        M0 = T @ Ginv  # image pixel → level-0 texel; row 2 still gives 1/z_c
        wrow = M0[2]
        # Inverse depth per pixel (affine in u, v): the horizon is w = 0, the sky w ≤ 0.
        us, vs = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
        wmap = (np.add.outer(wrow[1] * vs + wrow[2], wrow[0] * us)).astype(np.float32)
        # Texel footprint per pixel (geometric mean of the axes) is sqrt(|det M0|)/w^1.5; level L where it is
        # in [2^(L−b), 2^(L+1−b)), i.e. for inverse depths in (thr[L+1], thr[L]], thr[L] = (√|det| / 2^(L−b))^(2/3).
        k = _GROUND_SUPERSAMPLE
        sq = math.sqrt(abs(np.linalg.det(M0)) / k)  # footprint of a sub-row of the supersampled band
        levels = len(self.ground_mips)
        thr = [(sq / 2.0 ** (L - _GROUND_MIP_BIAS)) ** (2.0 / 3.0) for L in range(levels)] + [0.0]
        # w is monotonic along a row, so its extremes are at the ends (taken from wmap: the masks use it too).
        row_lo, row_hi = np.minimum(wmap[:, 0], wmap[:, -1]), np.maximum(wmap[:, 0], wmap[:, -1])
        # Strips short enough that a band slanted by the roll crosses one within ~_STRIP_SPAN_PX columns.
        strip = int(np.clip(_STRIP_SPAN_PX * abs(wrow[0]) / max(abs(wrow[1]), 1e-15), 8, 64))
        for L in range(levels):
            lo, hi = thr[L + 1], (math.inf if L == 0 else thr[L])
            rows = np.flatnonzero((row_hi > lo) & (row_lo <= hi))
            if not len(rows):
                continue
            # In strips of rows, each warped only over the columns where this level's band crosses it: with the
            # camera rolled, a band is a slanted stripe whose bounding rows would cover much of the image.
            for v0 in range(int(rows[0]), int(rows[-1]) + 1, strip):
                v1 = min(v0 + strip, int(rows[-1]) + 1)
                u0, u1 = _band_columns(wrow, lo, hi, v0, v1 - 1, w)
                if u1 <= u0:
                    continue
                sub_rows = np.array([[1.0, 0.0, u0], [0.0, 1.0 / k, v0 + 0.5 / k - 0.5], [0.0, 0.0, 1.0]])
                M = _mip_matrix(L) @ M0 @ sub_rows
                band = cv2.warpPerspective(self.ground_mips[L], M, (u1 - u0, k * (v1 - v0)), flags=_WARP,
                                           borderMode=cv2.BORDER_WRAP)  # fmt: skip
                if k > 1:
                    band = cv2.resize(band, (u1 - u0, v1 - v0), interpolation=cv2.INTER_AREA)
                sub = wmap[v0:v1, u0:u1]
                cv2.copyTo(band, ((sub > lo) & (sub <= hi)).view(np.uint8), img[v0:v1, u0:u1])
        sky_rows = np.flatnonzero(row_lo <= 0.0)
        if len(sky_rows):
            r1 = int(sky_rows[-1]) + 1
            sub = wmap[:r1]
            # Height above the horizon in pixels is −w/|∇w|: 205 at the horizon, 232 from 340 px up.
            grad = math.hypot(wrow[0], wrow[1]) or 1.0
            sky = cv2.min(cv2.convertScaleAbs(sub, alpha=-0.08 / grad, beta=205.0), 232)
            cv2.copyTo(sky, (sub <= 0.0).view(np.uint8), img[:r1])
        if geo_out is not None:
            geo_out.ids[wmap > 0.0] = GROUND
            geo_out.ground = (nadir_e, -C_n_e[:, 2])

    def _visible_columns(self, pose: Pose) -> tuple[NDArray[np.int64], Arr]:
        """Columns within range and not wholly outside one side of the view frustum, far to near; distances."""
        if not len(self.col_centre):
            return np.zeros(0, np.int64), np.zeros(0)
        x = pose.to_camera(self.col_centre)
        dist = np.linalg.norm(x, axis=1)
        r, m = self.col_radius, self.model
        tx, ty = 0.5 * m.width_px / m.fx_px, 0.5 * m.height_px / m.fy_px
        # Distances to the four side planes of the frustum (outward normals (±1, 0, −t)/√(1 + t²)).
        ok = (dist - r <= self.render_range_m) & (x[:, 2] + r > _NEAR_M)
        ok &= (np.abs(x[:, 0]) - tx * x[:, 2]) / math.hypot(1.0, tx) <= r
        ok &= (np.abs(x[:, 1]) - ty * x[:, 2]) / math.hypot(1.0, ty) <= r
        idx = np.flatnonzero(ok)
        idx = idx[np.argsort(-dist[idx], kind="stable")]
        return idx, dist[idx]

    def _columns(self, pose: Pose, img: U8, geo_out: RenderGeometry | None) -> None:
        vis, vis_dist = self._visible_columns(pose)
        if not len(vis):
            return
        w, h = self.size
        K, R, cam = pose.K, pose.C_e_c, pose.p_cam_e
        fx, res, top = K[0, 0], self.column_res_m, len(self.column_mips) - 1
        view = cam - self.f_centre[vis]  # (V, 5, 3)
        front = np.einsum("vfk,vfk->vf", self.f_normal[vis], view) > 0.0  # back faces culled
        fv, ff = np.nonzero(front)  # row-major: faces of the far columns first
        cj = vis[fv]
        corners = pose.to_camera(self.f_corners[cj, ff].reshape(-1, 3)).reshape(-1, 4, 3)
        z = np.maximum(corners[..., 2:3], _NEAR_M)
        px = corners[..., :2] / z * fx + K[:2, 2]
        clipped = corners[..., 2].min(axis=1) < _NEAR_M
        # Texel footprint at the face centre: depth/f, stretched by the obliquity (geometric mean), → mip level.
        vw = view[fv, ff]
        dist = np.linalg.norm(vw, axis=1)
        z_ctr = (vw @ R.T)[:, 2] * -1.0
        cos_inc = np.abs(np.einsum("nk,nk->n", self.f_normal[cj, ff], vw)) / dist
        fp = np.maximum(z_ctr, _NEAR_M) / fx / res / np.sqrt(np.maximum(cos_inc, 0.05))
        lev = np.clip(np.ceil(np.log2(fp)), 0, top).astype(np.int64)  # at most one texel per pixel
        # Face plane (s, t) → pixel: K [R a1, R a2, R (o − cam)]; then ROI pixel → texel of the level's window.
        Hp = K @ np.stack([self.f_a1[cj, ff] @ R.T, self.f_a2[cj, ff] @ R.T, (self.f_origin[cj, ff] - cam) @ R.T], -1)
        bb_lo, bb_hi = np.floor(px.min(axis=1)).astype(np.int64), np.ceil(px.max(axis=1)).astype(np.int64) + 1
        c0, r0 = np.maximum(bb_lo[:, 0], 0), np.maximum(bb_lo[:, 1], 0)
        c1, r1 = np.minimum(bb_hi[:, 0], w), np.minimum(bb_hi[:, 1], h)
        scale = 0.5**lev
        t0 = self.f_tex0[cj, ff]
        span = self.f_ext[cj, ff] / res
        win0 = np.floor((t0 + 0.5) * scale[:, None] - 0.5).astype(np.int64)
        win1 = np.ceil((t0 + span + 0.5) * scale[:, None] - 0.5).astype(np.int64) + 1
        mip = np.zeros((len(lev), 3, 3))
        mip[:, 0, 0] = mip[:, 1, 1] = scale
        mip[:, :2, 2] = (0.5 * scale - 0.5)[:, None] - win0
        mip[:, 2, 2] = 1.0
        M = mip @ self.f_A[cj, ff] @ np.linalg.inv(Hp) @ _batch_shift(r0, c0)
        starts = np.searchsorted(fv, np.arange(len(vis) + 1))
        tgt = self._target_vertices(pose, vis)
        for v in range(len(vis)):
            for i in range(starts[v], starts[v + 1]):
                if c1[i] <= c0[i] or r1[i] <= r0[i]:
                    continue
                if clipped[i]:
                    # Part of the face is behind the camera: its rays there hit the plane behind us, which the
                    # texture window would not exclude. Draw the near-clipped polygon through a mask instead.
                    self._face_masked(
                        pose,
                        corners[i],
                        M[i],
                        lev[i],
                        win0[i],
                        win1[i],
                        (r0[i], r1[i], c0[i], c1[i]),
                        img,
                        geo_out,
                        (self.f_origin[cj[i], ff[i]], self.f_normal[cj[i], ff[i]]),
                    )
                    continue
                src = self.column_mips[lev[i]][win0[i, 1] : win1[i, 1], win0[i, 0] : win1[i, 0]]
                roi = img[r0[i] : r1[i], c0[i] : c1[i]]
                # Transparent border: only pixels that sample inside the face's window are written.
                cv2.warpPerspective(src, M[i], roi.shape[::-1], dst=roi, flags=_WARP, borderMode=cv2.BORDER_TRANSPARENT)
                if geo_out is not None:
                    mask = np.zeros_like(roi)
                    cv2.warpPerspective(np.full_like(src, 255), M[i], roi.shape[::-1], dst=mask, flags=_WARP,
                                        borderMode=cv2.BORDER_TRANSPARENT)  # fmt: skip
                    geo_out.ids[r0[i] : r1[i], c0[i] : c1[i]][mask > 0] = 2 + len(geo_out.planes)
                    geo_out.planes.append((self.f_origin[cj[i], ff[i]], self.f_normal[cj[i], ff[i]]))
            self._draw_targets(tgt, v, vis[v], bool(vis_dist[v] < _TARGET_SUPERSAMPLE_M), img, geo_out)

    def _face_masked(
        self, pose: Pose, corners_c: Arr, M: Arr, lev: int, win0: NDArray[np.int64], win1: NDArray[np.int64],
        roi_box: tuple[int, int, int, int], img: U8, geo_out: RenderGeometry | None, plane: tuple[Arr, Arr],
    ) -> None:  # fmt: skip
        r0, r1, c0, c1 = roi_box
        poly = _clip_near(corners_c)
        if len(poly) < 3:
            return
        px = poly[:, :2] / poly[:, 2:3] * pose.K[0, 0] + pose.K[:2, 2] - [c0, r0]
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        cv2.fillConvexPoly(mask, np.rint(px * (1 << _SHIFT)).astype(np.int32), 255, cv2.LINE_8, _SHIFT)
        src = self.column_mips[lev][win0[1] : win1[1], win0[0] : win1[0]]
        patch = cv2.warpPerspective(src, M, (c1 - c0, r1 - r0), flags=_WARP, borderMode=cv2.BORDER_REPLICATE)
        cv2.copyTo(patch, mask, img[r0:r1, c0:c1])
        if geo_out is not None:
            geo_out.ids[r0:r1, c0:c1][mask > 0] = 2 + len(geo_out.planes)
            geo_out.planes.append(plane)

    def _target_vertices(self, pose: Pose, vis: NDArray[np.int64]) -> tuple[Arr, NDArray[np.bool_], NDArray[np.int32]]:
        """Pixel vertices (V, H, 12, 2) of the visible columns' targets, which are drawable, and the vertices in
        fixed point for drawing straight onto the image."""
        world = self.t_world[vis]
        x = pose.to_camera(world.reshape(-1, 3)).reshape(world.shape)
        ok = np.all(x[..., 2] > _NEAR_M, axis=2)
        px = x[..., :2] / np.maximum(x[..., 2:3], _NEAR_M) * pose.K[0, 0] + pose.K[:2, 2]
        w, h = self.size
        lo, hi = px[:, :, :4].min(axis=2), px[:, :, :4].max(axis=2)
        ok &= np.all(hi >= -1.0, axis=2) & (lo[..., 0] <= w) & (lo[..., 1] <= h)  # on the image
        fixed = np.rint(np.clip(px, -1e5, 1e5) * (1 << _SHIFT)).astype(np.int32)
        return px, ok, fixed

    def _draw_targets(self, tgt: tuple[Arr, NDArray[np.bool_], NDArray[np.int32]], v: int, j: int, near: bool,
                      img: U8, geo_out: RenderGeometry | None) -> None:  # fmt: skip
        """2×2 checkers centred on column j's landmarks (an X-corner at each landmark point).

        OpenCV anti-aliases polygon edges along x only (rows are whole scanlines: a 0.29 px rms error of
        horizontal edges), so ``near`` targets are drawn on a k× taller copy of their ROI and box-filtered back.
        """
        sel = tgt[1][v]
        if not sel.any():
            return
        px = tgt[0][v][sel]
        if near:
            w, h = self.size
            k = _TARGET_SUPERSAMPLE
            lo = np.maximum(np.floor(px.min(axis=1)).astype(int), 0)
            hi = np.minimum(np.ceil(px.max(axis=1)).astype(int) + 2, [w, h])
            # One small tall canvas per target: a column's targets spread over its whole height.
            q_all = px - lo[:, None, :]
            q_all[..., 1] = (q_all[..., 1] + 0.5) * k - 0.5  # pixel centres of the tall copy
            q_all = np.rint(np.clip(q_all, -1e5, 1e5) * (1 << _SHIFT)).astype(np.int32)
            for (c0, r0), (c1, r1), q in zip(lo.tolist(), hi.tolist(), q_all, strict=True):
                if c1 <= c0 or r1 <= r0:
                    continue
                roi = img[r0:r1, c0:c1]
                big = np.repeat(roi, k, axis=0)
                cv2.fillConvexPoly(big, q[0:4], 235, cv2.LINE_AA, _SHIFT)
                cv2.fillPoly(big, [q[4:8], q[8:12]], 20, cv2.LINE_AA, _SHIFT)
                roi[:] = cv2.resize(big, (c1 - c0, r1 - r0), interpolation=cv2.INTER_AREA)
        else:
            q = tgt[2][v][sel]
            cv2.fillPoly(img, list(q[:, 0:4]), 235, cv2.LINE_AA, _SHIFT)
            cv2.fillPoly(img, list(q[:, 4:8]) + list(q[:, 8:12]), 20, cv2.LINE_AA, _SHIFT)
        if geo_out is not None:
            for kk, t in zip(np.flatnonzero(sel).tolist(), tgt[2][v][sel], strict=True):
                cv2.fillConvexPoly(geo_out.ids, t[0:4], 2 + len(geo_out.planes), cv2.LINE_8, _SHIFT)
                geo_out.planes.append((self.col_points[j, kk], self.col_fwd[j]))
