"""The KLT tracker on synthetic textures with known motion, and the camera model's undistortion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from companion.camera.model import CameraModel
from companion.camera.tracker import Tracker, TrackerConfig

W, H = 640, 480


def texture(seed: int, h: int, w: int, blur: float = 3.0) -> np.ndarray:
    """Smooth random texture (blurred white noise), full uint8 range."""
    n = np.random.default_rng(seed).normal(size=(h, w)).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), blur)
    return cv2.normalize(n, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


BIG = texture(7, 800, 1000)


def crop(dx: int, dy: int) -> np.ndarray:
    return np.ascontiguousarray(BIG[100 + dy : 100 + dy + H, 100 + dx : 100 + dx + W])


def match(a_ids: np.ndarray, b_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices into a and b of the ids both contain."""
    _, ia, ib = np.intersect1d(a_ids, b_ids, return_indices=True)
    return ia, ib


def test_integer_translation_is_followed_sub_pixel_with_stable_ids() -> None:
    tr = Tracker(CameraModel())
    first = prev = tr.step(crop(0, 0))
    assert len(first.ids) == 180
    errs = []
    for k in range(1, 8):
        r = tr.step(crop(3 * k, 2 * k))
        assert r.n_new == 0  # no re-detection needed: only a few tracks leave the image
        assert set(r.ids) <= set(prev.ids)  # ids carried over, none invented
        ia, ib = match(prev.ids, r.ids)
        errs.append(r.px[ib] - (prev.px[ia] - (3, 2)))
        prev = r
    e = np.concatenate(errs)
    rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    assert rms < 0.1, rms
    # The same id is the same texture point all along: frame 7 against frame 0.
    ia, ib = match(first.ids, prev.ids)
    assert len(ia) > 150
    np.testing.assert_allclose(prev.px[ib], first.px[ia] - (21, 14), atol=0.05)


def test_rotation_is_followed() -> None:
    big = texture(11, 1200, 1200)
    centre = (600.0, 600.0)

    def frame(angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
        M = cv2.getRotationMatrix2D(centre, angle_deg, 1.0)
        M[:, 2] += (W / 2 - centre[0], H / 2 - centre[1])
        return cv2.warpAffine(big, M, (W, H), flags=cv2.INTER_CUBIC), M

    tr = Tracker(CameraModel())
    img, M_prev = frame(0.0)
    prev = tr.step(img)
    errs = []
    for k in range(1, 6):
        img, M = frame(1.0 * k)  # 1° per frame: up to 7 px at the corners
        r = tr.step(img)
        ia, ib = match(prev.ids, r.ids)
        q = cv2.transform(prev.px[ia].reshape(-1, 1, 2), cv2.invertAffineTransform(M_prev)).reshape(-1, 2)
        truth = cv2.transform(q.reshape(-1, 1, 2), M).reshape(-1, 2)
        errs.append(r.px[ib] - truth)
        prev, M_prev = r, M
    e = np.concatenate(errs)
    rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    assert rms < 0.1, rms


def test_bucketing_spreads_features_over_every_cell() -> None:
    cfg = TrackerConfig()
    tr = Tracker(CameraModel(), cfg)
    r = tr.step(texture(3, H, W))
    counts = np.bincount(tr.cell_of(r.px), minlength=cfg.grid_cols * cfg.grid_rows)
    assert len(r.ids) == cfg.max_tracks
    assert counts.min() >= 1 and counts.max() <= -(-cfg.max_tracks // len(counts))
    d = np.linalg.norm(r.px[:, None] - r.px[None], axis=2) + np.eye(len(r.px)) * 1e9
    assert d.min() >= cfg.min_distance_px - 1e-6
    b = cfg.border_px
    assert np.all((r.px >= b) & (r.px <= np.array([W, H]) - 1 - b))


def test_textureless_cells_stay_empty() -> None:
    img = texture(4, H, W)
    img[:, W // 2 :] = 128  # the right half is a blank wall
    r = Tracker(CameraModel()).step(img)
    assert np.all(r.px[:, 0] < W // 2 + 12)


def test_redetection_after_large_occlusion_restores_the_count_with_new_ids() -> None:
    cfg = TrackerConfig()
    tr = Tracker(CameraModel(), cfg)
    r0 = tr.step(crop(0, 0))
    occluded = crop(1, 0)
    occluded[:, : int(W * 0.6)] = texture(99, H, W)[:, : int(W * 0.6)]  # something else fills 60% of the view
    r1 = tr.step(occluded)
    assert r1.n_tracked < cfg.redetect_fraction * cfg.max_tracks
    assert r1.n_new > 0 and len(r1.ids) >= 0.95 * cfg.max_tracks
    old = set(r0.ids)
    new = [i for i in r1.ids if i not in old]
    assert len(new) == r1.n_new and min(new) > max(old)  # new ids, never reused
    # The tracks behind the occluder are gone, but for the odd false match that FB cannot see (a patch of the
    # occluder that matches both ways; the epipolar solver's RANSAC takes those).
    hidden = r0.px[:, 0] < W * 0.6 - 12
    assert hidden.sum() > 90 and np.mean(np.isin(r0.ids[hidden], r1.ids)) < 0.05


PAINT = (200, 150, 360, 300)  # x0, y0, x1, y1


def painted_over(paint: str) -> tuple[np.ndarray, np.ndarray]:
    """Frame 0, and frame 1 moved by (2, 1) px with a region painted over (flat grey or another texture)."""
    img = crop(2, 1)
    x0, y0, x1, y1 = PAINT
    img[y0:y1, x0:x1] = 128 if paint == "flat" else texture(5, H, W)[y0:y1, x0:x1]
    return crop(0, 0), img


def covered(px: np.ndarray) -> np.ndarray:
    """Features whose whole LK window (21 px) lands on the paint in frame 1."""
    x0, y0, x1, y1 = PAINT
    x, y, half = px[:, 0] - 2, px[:, 1] - 1, 11
    return (x > x0 + half) & (x < x1 - half) & (y > y0 + half) & (y < y1 - half)


def test_forward_backward_check_rejects_a_patch_painted_over() -> None:
    f0, f1 = painted_over("flat")
    tr = Tracker(CameraModel())
    r0 = tr.step(f0)
    r1 = tr.step(f1)
    inside = covered(r0.px)
    survived = np.isin(r0.ids, r1.ids)
    assert inside.sum() >= 5 and not np.any(survived & inside)
    assert r1.n_lost_fb >= inside.sum()  # by the backward pass, not because forward LK failed
    x0, y0, x1, y1 = PAINT
    x, y = r0.px[:, 0], r0.px[:, 1]
    far = (x < x0 - 30) | (x > x1 + 30) | (y < y0 - 30) | (y > y1 + 30)
    assert survived[far].mean() > 0.95  # the rest of the image is unaffected


def test_forward_backward_check_on_a_textured_paint() -> None:
    """Over another texture, forward LK converges to a wrong match; the FB check is what rejects most of them
    (a false match that is consistent both ways passes: FB cannot see it)."""
    f0, f1 = painted_over("texture")
    rejected = {}
    for fb_max in (1.0, 1e9):
        tr = Tracker(CameraModel(), TrackerConfig(fb_max_px=fb_max))
        r0 = tr.step(f0)
        r1 = tr.step(f1)
        inside = covered(r0.px)
        rejected[fb_max] = int(np.sum(inside & ~np.isin(r0.ids, r1.ids)))
    assert inside.sum() >= 5
    assert rejected[1.0] >= 0.5 * inside.sum() and rejected[1e9] <= 1


def test_ids_are_never_reused_after_reset() -> None:
    tr = Tracker(CameraModel())
    a = tr.step(crop(0, 0))
    tr.reset()
    b = tr.step(crop(0, 0))
    assert b.ids.min() > a.ids.max()
    assert b.ids.dtype == np.int64 and b.uv.shape == (len(b.ids), 2)


def test_wrong_frame_size_is_refused() -> None:
    with pytest.raises(ValueError, match="does not match"):
        Tracker(CameraModel()).step(np.zeros((240, 320), np.uint8))


def grid() -> np.ndarray:
    u, v = np.meshgrid(np.linspace(-0.75, 0.75, 16), np.linspace(-0.5, 0.5, 11))
    return np.column_stack([u.ravel(), v.ravel()])


def test_radtan_undistortion_recovers_normalized_coordinates() -> None:
    m = CameraModel(
        752, 480, 458.654, 457.296, 367.215, 248.375, "radtan", [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    )
    xy = grid()
    px, _ = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3), np.zeros(3), m.K, m.D)
    px = px.reshape(-1, 2)
    assert np.all((px > 0) & (px < (752, 480)))  # the grid spans the image, corners included
    np.testing.assert_allclose(m.undistort(px), xy, atol=1e-6, rtol=0)


def test_equidistant_and_pinhole_undistortion() -> None:
    m = CameraModel(distortion="equidistant", distortion_coeffs=[0.1, -0.05, 0.01, -0.002])
    xy = grid() * 0.4
    px, _ = cv2.fisheye.projectPoints(
        np.column_stack([xy, np.ones(len(xy))]).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), m.K, m.D
    )
    np.testing.assert_allclose(m.undistort(px.reshape(-1, 2)), xy, atol=1e-6, rtol=0)
    pin = CameraModel()
    np.testing.assert_allclose(pin.undistort(xy * pin.fx_px + (pin.cx_px, pin.cy_px)), xy, atol=1e-12)
    assert pin.undistort(np.zeros((0, 2))).shape == (0, 2)
