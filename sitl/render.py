"""Camera images rendered from truth: a textured ground plane, textured landmark columns, sky.

The pose math is that of :func:`sitl.sensors.camera_points` (camera at vehicle + C_b_n·lever, x_c = C_b_c ·
C_b_n^T · C_n_e^T · (X_e − p_cam_e)); the intrinsics are the scenario's :class:`~sitl.sensors.CameraModel`
(undistorted pinhole). Everything is drawn by homographies of world-fixed textures, so a scene point keeps
its texture from frame to frame and a tracker sees rigid motion:

- ground: the plane at the scenario's ground level, tangent below the vehicle, textured with a seeded periodic
  ortho texture (``ground_px``² texels of ``ground_res_m``, tiled beyond). One warp per mip level, each over the
  band of image rows whose footprint suits that level, so the far field is filtered instead of aliased;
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

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.nav import earth

from . import geo
from .sensors import CameraModel
from .trajectory import TruthSamples

Arr = NDArray[np.float64]
U8 = NDArray[np.uint8]

SKY, GROUND = 0, 1  # ids in RenderGeometry.ids; faces and targets follow from 2
_NEAR_M = 0.5  # near clipping plane of the columns
_SHIFT = 4  # fractional bits of polygon vertices: 1/16 px
_COLUMN_HALF_M = 1.0
_TARGET_HALF_M = 0.6
_WARP = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP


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


def _blocks(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, ...], weights: tuple[float, ...]) -> Arr:
    """Periodic multi-scale value noise of square cells (sizes must divide ``shape``): corners at every scale."""
    out = np.zeros(shape)
    for cell, wgt in zip(cells, weights, strict=True):
        g = rng.uniform(-1.0, 1.0, (shape[0] // cell, shape[1] // cell))
        out += wgt * np.kron(g, np.ones((cell, cell)))
    return out


def _to_u8(a: Arr, lo: float, hi: float) -> U8:
    a = (a - a.min()) / max(float(np.ptp(a)), 1e-12)
    return np.clip(lo + (hi - lo) * a, 0, 255).astype(np.uint8)


def _periodic_blur(img: Arr, sigma: float) -> Arr:
    """Gaussian blur that keeps a tile periodic (wrap border), as an anti-alias of the cell edges."""
    return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_WRAP)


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


def _shift(r0: int, c0: int = 0) -> Arr:
    """ROI pixel → image pixel."""
    return np.array([[1.0, 0.0, c0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])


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


@dataclass(frozen=True)
class _Face:
    """A textured planar rectangle: corners origin + {0, l1}·a1 + {0, l2}·a2 (ECEF), texture offset (texels)."""

    origin: Arr
    a1: Arr
    a2: Arr
    l1: float
    l2: float
    offset: tuple[float, float]

    @property
    def normal(self) -> Arr:
        return np.cross(self.a1, self.a2)

    def corners(self) -> Arr:
        o, u, v = self.origin, self.a1 * self.l1, self.a2 * self.l2
        return np.array([o, o + u, o + u + v, o + v])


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
        render_range_m: float = 400.0,
    ) -> None:
        self.model, self.ground_alt_m, self.seed = model, float(ground_alt_m), int(seed)
        self.noise_sigma, self.render_range_m = float(noise_sigma), float(render_range_m)
        self.lat0, self.lon0 = origin_lat_lon_rad
        self.size = (model.width_px, model.height_px)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x52454E44]))  # "REND": clear of sensor streams
        # Ground: fields (128 m), plots (32 m), bushes (8 m), clutter (2 m), grain; all periodic in the tile.
        g = _blocks(rng, (ground_px, ground_px), (256, 64, 16, 4, 1), (1.0, 0.8, 0.7, 0.5, 0.15))
        self.ground_res_m, self.ground_px = float(ground_res_m), ground_px
        self.ground_mips = _pyramid(_to_u8(_periodic_blur(g, 0.7), 25.0, 200.0), 8)
        # Columns: bold patchwork (1.9 m, 0.5 m, 0.12 m cells) on 256 × 4096 texels of 3 cm, shared by all faces.
        c = _blocks(rng, (4096, 256), (64, 16, 4), (1.0, 0.8, 0.6))
        self.column_res_m = float(column_res_m)
        self.column_mips = _pyramid(_to_u8(_periodic_blur(c, 0.6), 10.0, 245.0), 6)
        self._build_columns(np.asarray(landmarks_ecef, float).reshape(-1, 3), points_per_column, rng)
        self._sky_cache: dict[int, U8] = {}

    # ---- world ----------------------------------------------------------------------------------------------
    def _build_columns(self, lm: Arr, per: int, rng: np.random.Generator) -> None:
        """Boxes around each group of ``per`` consecutive landmarks (make_landmarks order: along the track, two
        sides), oriented along the wall (the direction to the neighbouring columns of the same side)."""
        n_col = len(lm) // per if per > 0 else 0
        self.landmarks_ecef = lm
        pts = lm[: n_col * per].reshape(n_col, per, 3)
        self.col_base, self.col_up, self.col_fwd, self.col_right, self.col_height = [], [], [], [], []
        geod = [earth.ecef_to_geodetic(p) for p in pts.mean(axis=1)]
        for j, (lat, lon, _) in enumerate(geod):
            C = earth.C_n_e(lat, lon)
            up = -C[:, 2]
            a, b = min(j + 2, n_col - 1), max(j - 2, 0)  # stride 2: the same side
            d = pts[a].mean(0) - pts[b].mean(0) if a != b else C[:, 0]
            d = d - (d @ up) * up
            fwd = d / np.linalg.norm(d)
            self.col_base.append(earth.geodetic_to_ecef(lat, lon, self.ground_alt_m))
            self.col_up.append(up)
            self.col_fwd.append(fwd)
            self.col_right.append(np.cross(up, fwd))  # right of the direction of travel, horizontal
            self.col_height.append(float(max((p - self.col_base[-1]) @ up for p in pts[j])) + 2.0)
        self.col_points = pts
        self.col_centre = np.array([b + 0.5 * h * u for b, u, h in zip(self.col_base, self.col_up, self.col_height,
                                                                      strict=True)]).reshape(-1, 3)  # fmt: skip
        self.col_radius = np.array([math.hypot(0.5 * h, _COLUMN_HALF_M * 1.5) for h in self.col_height])
        th, tw = self.column_mips[0].shape
        self.col_offsets = rng.uniform(0.0, 1.0, (n_col, 5, 2)) * [tw, th]
        self._faces: dict[int, list[_Face]] = {}

    def column_faces(self, j: int) -> list[_Face]:
        """The five faces of box j (front, right, back, left, top), outward normals."""
        if j in self._faces:
            return self._faces[j]
        b, u, f, r, h = self.col_base[j], self.col_up[j], self.col_fwd[j], self.col_right[j], self.col_height[j]
        s = _COLUMN_HALF_M
        c = [b - s * f - s * r, b - s * f + s * r, b + s * f + s * r, b + s * f - s * r]  # counter-clockwise seen
        sides = [c[0], c[1], c[2], c[3]]  # from above (FRD: right of forward); face k spans c[k] → c[k+1]
        faces = []
        for k in range(4):
            p, q = sides[k], sides[(k + 1) % 4]
            a1 = (q - p) / (2 * s)
            faces.append(_Face(p, a1, u, 2 * s, h, tuple(self.col_offsets[j, k])))
        faces.append(_Face(c[0] + h * u, f, r, 2 * s, 2 * s, tuple(self.col_offsets[j, 4])))
        self._faces[j] = faces
        return faces

    # ---- rendering ------------------------------------------------------------------------------------------
    def render(self, state: TruthSamples, seq: int, geometry: bool = False) -> tuple[U8, RenderGeometry | None]:
        """The frame at the first epoch of ``state``; ``seq`` seeds its pixel noise (same seed, state and seq →
        the same image). With ``geometry`` also what each pixel shows (slower)."""
        pose = Pose.from_truth(state, self.model)
        w, h = self.size
        img = np.empty((h, w), np.uint8)
        geo_out = None
        if geometry:
            ids = np.full((h, w), SKY, np.int32)
            geo_out = RenderGeometry(pose, ids, (np.zeros(3), np.zeros(3)))
        self._ground_and_sky(pose, img, geo_out)
        self._columns(pose, img, geo_out)
        if self.noise_sigma > 0:
            noise = np.empty((h, w), np.int16)
            # OpenCV's RNG (thread-local; seeded per frame so that the image does not depend on render order)
            # is 3× faster than numpy's normal() on a full frame.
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
        # Plane (north a, east b) → pixel: K [c1 c2 −C_n_c p] [a b 1]; its inverse's last row is 1/z_c per pixel.
        G = pose.K @ np.column_stack([C_n_c[:, 0], C_n_c[:, 1], -C_n_c @ p_n])
        Ginv = np.linalg.inv(G)
        Ginv /= Ginv[2] @ [0.5 * w, 0.5 * h, 1.0] * 0 + 1.0  # keep scale: row 2 · [u v 1] = 1/z_c exactly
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
        M0 = T @ Ginv  # image pixel → level-0 texel, w = 1/z_c
        wrow = M0[2]
        # Inverse depth per pixel (affine in u, v): the horizon is w = 0, the sky w ≤ 0.
        us, vs = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
        wmap = (np.add.outer(wrow[1] * vs + wrow[2], wrow[0] * us)).astype(np.float32)
        # Texel footprint per pixel (geometric mean of the axes) is sqrt(|det M0|)/w^1.5; level L where it
        # reaches 2^L, i.e. inverse depth below thr[L] = (sqrt|det M0| / 2^L)^(2/3).
        sq = math.sqrt(abs(np.linalg.det(M0)))
        levels = len(self.ground_mips)
        thr = [(sq / 2.0**L) ** (2.0 / 3.0) for L in range(levels)] + [0.0]
        row_lo = np.minimum(wrow[2] + wrow[1] * vs, wrow[2] + wrow[1] * vs + wrow[0] * (w - 1))
        row_hi = np.maximum(wrow[2] + wrow[1] * vs, wrow[2] + wrow[1] * vs + wrow[0] * (w - 1))
        for L in range(levels):
            lo, hi = thr[L + 1], (math.inf if L == 0 else thr[L])  # level L: lo < w ≤ hi (L0: all nearer)
            rows = np.flatnonzero((row_hi > lo) & (row_lo <= hi))
            if not len(rows):
                continue
            r0, r1 = int(rows[0]), int(rows[-1]) + 1
            M = _mip_matrix(L) @ M0 @ _shift(r0)
            band = cv2.warpPerspective(self.ground_mips[L], M, (w, r1 - r0), flags=_WARP, borderMode=cv2.BORDER_WRAP)
            sub = wmap[r0:r1]
            mask = ((sub > lo) & (sub <= hi)).view(np.uint8)
            cv2.copyTo(band, mask, img[r0:r1])
        sky_rows = np.flatnonzero(row_lo <= 0.0)
        if len(sky_rows):
            r1 = int(sky_rows[-1]) + 1
            sub = wmap[:r1]
            # Distance above the horizon in pixels is −w/|∇w|: 232 high up, 205 at the horizon.
            grad = math.hypot(wrow[0], wrow[1]) or 1.0
            sky = cv2.min(cv2.convertScaleAbs(sub, alpha=-0.08 / grad, beta=205.0), 232)
            cv2.copyTo(sky, (sub <= 0.0).view(np.uint8), img[:r1])
        if geo_out is not None:
            geo_out.ids[wmap > 0.0] = GROUND
            geo_out.ground = (nadir_e, -C_n_e[:, 2])

    def _visible_columns(self, pose: Pose) -> NDArray[np.int64]:
        """Columns within range and not wholly outside one side of the view frustum, far to near."""
        if not len(self.col_centre):
            return np.zeros(0, np.int64)
        x = pose.to_camera(self.col_centre)
        dist = np.linalg.norm(x, axis=1)
        r = self.col_radius
        m = self.model
        tx, ty = 0.5 * m.width_px / m.fx_px, 0.5 * m.height_px / m.fy_px
        # Signed distances to the four side planes of the frustum (normals pointing outward).
        nx, ny = 1.0 / math.hypot(1.0, tx), 1.0 / math.hypot(1.0, ty)
        ok = (dist - r <= self.render_range_m) & (x[:, 2] + r > _NEAR_M)
        ok &= ((np.abs(x[:, 0]) - tx * x[:, 2]) * nx <= r) & ((np.abs(x[:, 1]) - ty * x[:, 2]) * ny <= r)
        idx = np.flatnonzero(ok)
        return idx[np.argsort(-dist[idx], kind="stable")]

    def _columns(self, pose: Pose, img: U8, geo_out: RenderGeometry | None) -> None:
        w, h = self.size
        fx = pose.K[0, 0]
        th, tw = self.column_mips[0].shape
        res = self.column_res_m
        for j in self._visible_columns(pose).tolist():
            for face in self.column_faces(j):
                cam = pose.p_cam_e
                ctr = face.origin + 0.5 * (face.a1 * face.l1 + face.a2 * face.l2)
                n = face.normal
                view = cam - ctr
                if n @ view <= 0.0:  # back face
                    continue
                poly = _clip_near(pose.to_camera(face.corners()))
                if len(poly) < 3:
                    continue
                px = poly[:, :2] / poly[:, 2:3] * fx + pose.K[:2, 2]
                c0, r0 = max(int(math.floor(px[:, 0].min())), 0), max(int(math.floor(px[:, 1].min())), 0)
                c1, r1 = min(int(math.ceil(px[:, 0].max())) + 1, w), min(int(math.ceil(px[:, 1].max())) + 1, h)
                if c1 <= c0 or r1 <= r0:
                    continue
                # Texel footprint at the face centre (geometric mean: depth/f, stretched by the obliquity).
                x_ctr = pose.to_camera(ctr)[0]
                cos_inc = abs(float(n @ view)) / float(np.linalg.norm(view))
                fp = max(float(x_ctr[2]), _NEAR_M) / fx / res / math.sqrt(max(cos_inc, 0.05))
                L = int(np.clip(math.ceil(math.log2(max(fp, 1e-9))), 0, len(self.column_mips) - 1))
                # Face plane (s, t) → pixel, texel (tx, ty) = (s/res + ox, (l2 − t)/res + oy).
                R = pose.C_e_c
                Hp = pose.K @ np.column_stack([R @ face.a1, R @ face.a2, R @ (face.origin - cam)])
                A = np.array([[1.0 / res, 0.0, face.offset[0] % tw],
                              [0.0, -1.0 / res, (face.l2 / res + face.offset[1]) % th], [0.0, 0.0, 1.0]])  # fmt: skip
                M = _mip_matrix(L) @ A @ np.linalg.inv(Hp) @ _shift(r0, c0)
                patch = cv2.warpPerspective(
                    self.column_mips[L], M, (c1 - c0, r1 - r0), flags=_WARP, borderMode=cv2.BORDER_WRAP
                )
                mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
                verts = np.rint((px - [c0, r0]) * (1 << _SHIFT)).astype(np.int32)
                cv2.fillConvexPoly(mask, verts, 255, cv2.LINE_8, _SHIFT)
                cv2.copyTo(patch, mask, img[r0:r1, c0:c1])
                if geo_out is not None:
                    geo_out.ids[r0:r1, c0:c1][mask > 0] = 2 + len(geo_out.planes)
                    geo_out.planes.append((face.origin, n))
            self._targets(pose, j, img, geo_out)

    def _targets(self, pose: Pose, j: int, img: U8, geo_out: RenderGeometry | None) -> None:
        """2×2 checkers centred on the column's landmarks, in the plane across the wall direction."""
        pts = self.col_points[j]
        r, u, f = self.col_right[j], self.col_up[j], self.col_fwd[j]
        s = _TARGET_HALF_M
        # Quadrant corners around each centre: the square, then its top-left and bottom-right quarters.
        offs = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1], [-1, 1], [0, 1], [0, 0], [-1, 0], [0, 0], [1, 0],
                         [1, -1], [0, -1]], float) * s  # fmt: skip
        world = pts[:, None, :] + offs[None, :, 0:1] * r + offs[None, :, 1:2] * u
        x = pose.to_camera(world.reshape(-1, 3)).reshape(len(pts), len(offs), 3)
        ok = np.all(x[:, :, 2] > _NEAR_M, axis=1)
        if not ok.any():
            return
        x = x[ok]
        px = x[..., :2] / x[..., 2:3] * pose.K[0, 0] + pose.K[:2, 2]
        v = np.rint(px * (1 << _SHIFT)).astype(np.int32)
        # Sign of the view across the target (seen from behind the checker is mirrored, still a checker).
        cv2.fillPoly(img, list(v[:, 0:4]), 235, cv2.LINE_AA, _SHIFT)
        dark = [q for t in v for q in (t[4:8], t[8:12])]
        cv2.fillPoly(img, dark, 20, cv2.LINE_AA, _SHIFT)
        if geo_out is not None:
            for k, t in zip(np.flatnonzero(ok).tolist(), v, strict=True):
                cv2.fillConvexPoly(geo_out.ids, t[0:4], 2 + len(geo_out.planes), cv2.LINE_8, _SHIFT)
                geo_out.planes.append((pts[k], f))
