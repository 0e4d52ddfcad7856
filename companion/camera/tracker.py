"""KLT feature tracker: bucketed Shi–Tomasi detection, pyramidal Lucas–Kanade with a forward–backward check.

Pure: images in, tracks out; no clock, file or socket. Track ids come from a monotonic counter and are never
reused, so a consumer can match tracks across any two frames by id alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .model import CameraModel


@dataclass
class TrackerConfig:
    max_tracks: int = 180
    grid_cols: int = 8  # detection buckets across the image
    grid_rows: int = 6
    redetect_fraction: float = 0.6  # detect again when fewer than this fraction of max_tracks survive
    min_distance_px: float = 15.0  # between features, new and old
    quality_level: float = 0.01  # Shi–Tomasi: weakest accepted corner relative to the image's strongest
    block_size_px: int = 5  # Shi–Tomasi structure tensor window
    # Tracks closer than this to the image edge are dropped and none are detected there: LK's window would
    # reach past the image, and the replicated border biases the estimate by tenths of a pixel.
    border_px: int = 10
    lk_window_px: int = 21
    lk_levels: int = 3  # pyramid levels above the full image
    lk_iterations: int = 30
    lk_epsilon_px: float = 0.01
    fb_max_px: float = 1.0  # forward–backward round-trip error above which a track is dropped


@dataclass(frozen=True, slots=True)
class TrackResult:
    """Tracks of one frame (all arrays in the same order)."""

    ids: NDArray[np.int64]
    uv: NDArray[np.float64]  # (N, 2) undistorted normalized coordinates
    px: NDArray[np.float64]  # (N, 2) pixel positions (distorted image), for debugging and display
    n_tracked: int  # tracks carried over from the previous frame
    n_lost_lk: int  # dropped because LK did not converge or left the image
    n_lost_fb: int  # dropped by the forward–backward check
    n_new: int  # detected in this frame


class Tracker:
    """Tracks features from frame to frame. Feed every frame of one camera, in order, to :meth:`step`."""

    def __init__(self, model: CameraModel, cfg: TrackerConfig | None = None) -> None:
        self.model = model
        self.cfg = cfg or TrackerConfig()
        c = self.cfg
        self._win = (c.lk_window_px, c.lk_window_px)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, c.lk_iterations, c.lk_epsilon_px)
        n_cells = c.grid_cols * c.grid_rows
        # Each cell's share of max_tracks; the remainder goes to cells spread evenly over the grid.
        self._share = np.full(n_cells, c.max_tracks // n_cells, dtype=np.int64)
        r = c.max_tracks % n_cells
        self._share[(np.arange(r) * n_cells) // max(r, 1)] += 1
        self._cell_w = model.width_px / c.grid_cols
        self._cell_h = model.height_px / c.grid_rows
        self._border_mask = np.zeros((model.height_px, model.width_px), np.uint8)
        b = c.border_px
        self._border_mask[b : model.height_px - b, b : model.width_px - b] = 255
        self._next_id = 0
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame and all tracks (ids keep counting up)."""
        self._prev: NDArray[np.uint8] | None = None
        self._ids = np.zeros(0, np.int64)
        self._px = np.zeros((0, 2), np.float32)

    def cell_of(self, px: NDArray[np.floating]) -> NDArray[np.int64]:
        """Grid cell index (row-major) of each pixel position."""
        p = np.asarray(px).reshape(-1, 2)
        col = np.clip((p[:, 0] / self._cell_w).astype(np.int64), 0, self.cfg.grid_cols - 1)
        row = np.clip((p[:, 1] / self._cell_h).astype(np.int64), 0, self.cfg.grid_rows - 1)
        return row * self.cfg.grid_cols + col

    def step(self, gray: NDArray[np.uint8]) -> TrackResult:
        """Track into ``gray`` (uint8, the model's size), re-detect when needed, return this frame's tracks."""
        m = self.model
        if gray.dtype != np.uint8 or gray.shape != (m.height_px, m.width_px):
            raise ValueError(
                f"frame {gray.shape[1] if gray.ndim > 1 else '?'}x{gray.shape[0]} {gray.dtype} does not match "
                f"the camera model {m.width_px}x{m.height_px} uint8"
            )
        n_tracked = lost_lk = lost_fb = 0
        if self._prev is not None and len(self._ids):
            keep, lost_lk, lost_fb, p1 = self._track(self._prev, gray, self._px)
            self._ids, self._px = self._ids[keep], p1[keep]
            n_tracked = len(self._ids)
        n_new = 0
        if len(self._ids) < self.cfg.redetect_fraction * self.cfg.max_tracks:
            n_new = self._detect(gray)
        self._prev = gray.copy()  # the caller may reuse its buffer
        px = self._px.astype(np.float64)
        return TrackResult(self._ids.copy(), m.undistort(px), px, n_tracked, lost_lk, lost_fb, n_new)

    def _track(
        self, prev: NDArray[np.uint8], cur: NDArray[np.uint8], p0: NDArray[np.float32]
    ) -> tuple[NDArray[np.bool_], int, int, NDArray[np.float32]]:
        lk = {"winSize": self._win, "maxLevel": self.cfg.lk_levels, "criteria": self._criteria}
        pts = p0.reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, **lk)
        # Backward from where the forward pass landed: a feature whose patch changed (occlusion, a moving
        # object, a repeated texture) does not come back to where it started.
        p0r, st_b, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **lk)
        p1, p0r = p1.reshape(-1, 2), p0r.reshape(-1, 2)
        b, w, h = self.cfg.border_px, self.model.width_px, self.model.height_px
        inside = (p1[:, 0] >= b) & (p1[:, 0] <= w - 1 - b) & (p1[:, 1] >= b) & (p1[:, 1] <= h - 1 - b)
        ok_lk = (st.ravel() == 1) & inside & np.all(np.isfinite(p1), axis=1)
        fb = np.linalg.norm(p0r - p0, axis=1)
        ok_fb = (st_b.ravel() == 1) & (fb < self.cfg.fb_max_px)
        keep = ok_lk & ok_fb
        return keep, int(np.sum(~ok_lk)), int(np.sum(ok_lk & ~ok_fb)), p1

    def _detect(self, gray: NDArray[np.uint8]) -> int:
        """New features in the cells below their share, away from existing tracks."""
        c = self.cfg
        cells = self.cell_of(self._px)
        need = self._share - np.bincount(cells, minlength=len(self._share))
        if not np.any(need > 0):
            return 0
        mask = self._border_mask.copy()
        r = max(1, round(c.min_distance_px))
        for x, y in self._px:
            cv2.circle(mask, (round(float(x)), round(float(y))), r, 0, -1)
        # One detection over the whole image (sorted strongest first, minDistance enforced), then bucketing:
        # a relative quality threshold per image keeps textureless cells (sky, water) empty instead of
        # filling them with noise corners, and per-cell quotas keep the features spread.
        cand = cv2.goodFeaturesToTrack(
            gray,
            maxCorners=0,
            qualityLevel=c.quality_level,
            minDistance=c.min_distance_px,
            mask=mask,
            blockSize=c.block_size_px,
        )
        if cand is None:
            return 0
        cand = cand.reshape(-1, 2)
        cc = self.cell_of(cand)
        order = np.argsort(cc, kind="stable")  # within a cell, strongest first (GFTT's order)
        sorted_cells = cc[order]
        first = np.searchsorted(sorted_cells, sorted_cells, side="left")
        rank = np.arange(len(order)) - first
        take = order[rank < np.maximum(need, 0)[sorted_cells]]
        take.sort()
        new = cand[take].astype(np.float32)
        ids = np.arange(self._next_id, self._next_id + len(new), dtype=np.int64)
        self._next_id += len(new)
        self._ids = np.concatenate([self._ids, ids])
        self._px = np.concatenate([self._px, new]).astype(np.float32)
        return len(new)
