"""The mock autopilot's camera on Zenoh: rendered frames (``frames``) or ideal feature tracks (``tracks``), in
lockstep with the MAVLink stream.

Frame epochs are t_j = j/rate on the integer-µs grid of :func:`sitl.sensors.epochs_us`. The frame of t_j is
published right after the IMU epoch at t_j (or the first one after it, when the camera rate does not divide the
IMU rate), stamped with the autopilot boot time of t_j: the RAW_IMU clock, also after a ``time_jump`` reboot.
t_0 = 0 precedes the first IMU sample and is not published (its tracks are still drawn, so the noise of every
later frame is that of :func:`sitl.scenarios.simulate`). Both keys use congestion control DROP: a late frame is
worth less than the next one, and the simulator must never block on a slow subscriber.

Faults (driven by :class:`sitl.autopilot.MockAutopilot`): while :attr:`CameraStream.dark` is set (camera_blackout)
frames are black and tracks empty, still published on time; :meth:`CameraStream.suspend` / :meth:`resume`
(zenoh_restart) close the Zenoh session and open a new one, publishing nothing in between.
"""

from __future__ import annotations

import dataclasses
import re
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
import zenoh

from companion.adapters import tracks_codec
from companion.adapters.zenoh_io import ZenohConfig, image_key, open_session, tracks_key

from .render import Renderer
from .scenarios import Scenario, camera_world
from .sensors import CameraSim, epochs_us
from .trajectory import Truth

MODES = ("off", "tracks", "frames")
SOURCE_IDEAL = "sim-ideal"


class CameraStream:
    """Publishes the scenario's camera for ``mode`` "tracks" or "frames" on ``session``; call :meth:`on_epoch`
    after every IMU epoch and :meth:`close` at the end (before the session is closed)."""

    def __init__(
        self,
        session: zenoh.Session,
        scenario: Scenario,
        seed: int,
        truth: Truth,
        mode: str,
        vehicle: str = "uav1",
        rate_hz: float | None = None,
        reopen: Callable[[], zenoh.Session] | None = None,
    ) -> None:
        if mode not in MODES[1:]:
            raise ValueError(f"camera mode {mode!r} is not one of {MODES[1:]}")
        self.mode, self.truth = mode, truth
        self.model = dataclasses.replace(scenario.camera, rate_hz=float(rate_hz or scenario.camera.rate_hz))
        self._epochs_us = epochs_us(self.model.rate_hz, 0.0, truth.traj.duration_s).tolist()
        landmarks, cam_rng = camera_world(scenario, seed, truth)
        self.key = tracks_key(vehicle) if mode == "tracks" else image_key(vehicle)
        self.session, self._reopen = session, reopen
        self._pub: Any = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP)
        self._sim: CameraSim | None = None
        self._renderer: Renderer | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._ahead: Future[tuple[np.ndarray, float]] | None = None
        if mode == "tracks":
            self._sim = CameraSim(self.model, landmarks, cam_rng)
        else:
            self._renderer = Renderer.for_scenario(scenario, landmarks, seed)
            # Render one frame ahead on a worker thread (OpenCV releases the GIL): truth is known in advance, and
            # the image depends only on the seed and the epoch, so this changes timing only, never content.
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="sitl-render")
        self._j = 0  # next epoch index
        self.published, self.skipped = 0, 0
        self.dark, self.dark_frames = False, 0  # camera_blackout: black frames / empty tracks
        self.dropped_session_down = 0  # zenoh_restart: frames not published while the session is closed
        self.render_ms: list[float] = []
        self._closed = False
        self._skip_first()

    def _skip_first(self) -> None:
        if self._epochs_us and self._epochs_us[0] == 0:
            if self._sim is not None:
                self._sim.frame(self.truth.state([0.0]), 0)
            self._j = 1
        self._prefetch()

    def _render(self, j: int) -> tuple[np.ndarray, float]:
        assert self._renderer is not None
        t0 = time.perf_counter()
        img, _ = self._renderer.render(self.truth.state([self._epochs_us[j] * 1e-6]), j)
        return img, (time.perf_counter() - t0) * 1e3

    def _prefetch(self) -> None:
        if self._pool is not None and self._j < len(self._epochs_us):
            self._ahead = self._pool.submit(self._render, self._j)

    def on_epoch(self, t_s: float, boot_us: Callable[[float], int]) -> None:
        """Publish every frame whose epoch is ≤ sim time ``t_s``; ``boot_us`` maps sim time to boot µs."""
        t_us = round(t_s * 1e6)
        while not self._closed and self._j < len(self._epochs_us) and self._epochs_us[self._j] <= t_us:
            j, e_us = self._j, self._epochs_us[self._j]
            stamp = boot_us(e_us * 1e-6)
            if self._sim is not None:
                frame = self._sim.frame(self.truth.state([e_us * 1e-6]), j)  # also when skipped: keeps the noise
                ids, uv = (frame.ids[:0], frame.uv[:0]) if self.dark else (frame.ids, frame.uv)
                payload = tracks_codec.encode_tracks(
                    stamp, ids, uv, self.model.pixel_sigma, self.model.fx_px, self.model.fy_px, j,
                    camera_id=frame.camera_id, source=SOURCE_IDEAL,
                )  # fmt: skip
            else:
                assert self._ahead is not None
                img, ms = self._ahead.result()
                self.render_ms.append(ms)
                payload = tracks_codec.encode_image(stamp, j, np.zeros_like(img) if self.dark else img)
            self.dark_frames += self.dark
            self._j += 1
            self._prefetch()
            if stamp < 0:  # exposed before a reboot that the autopilot has already gone through
                self.skipped += 1
                continue
            if self._pub is None:
                self.dropped_session_down += 1
                continue
            self._pub.put(payload)
            self.published += 1

    def suspend(self) -> None:
        """Zenoh peer restart, first half: undeclare the publisher and close the session."""
        if self._pub is None or self._closed:
            return
        self._pub.undeclare()
        self._pub = None
        self.session.close()

    def resume(self) -> None:
        """Zenoh peer restart, second half: a new session (``reopen``) and publisher; raises what Zenoh raises."""
        if self._pub is not None or self._closed or self._reopen is None:
            return
        self.session = self._reopen()
        self._pub = self.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP)

    def close(self) -> None:
        """Stop rendering and undeclare the publisher (the session's owner closes :attr:`session` afterwards)."""
        if self._closed:
            return
        self._closed = True
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._pub is not None:
            self._pub.undeclare()

    def summary(self) -> dict[str, Any]:
        """The score's ``camera`` entry."""
        ms = np.array(self.render_ms)
        render = {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99))} if len(ms) else None
        return {
            "mode": self.mode,
            "key": self.key,
            "rate_hz": self.model.rate_hz,
            "published": self.published,
            "skipped_before_reboot": self.skipped,
            "render_ms": render,
            "dark_frames": self.dark_frames,
            "dropped_session_down": self.dropped_session_down,
        }


def open_zenoh(connect: Sequence[str], listen: Sequence[str]) -> zenoh.Session:
    """The simulator's peer session; raises ValueError with one line when Zenoh refuses an endpoint."""
    try:
        # Shared memory on: the camera worker's images (300 KiB) go through it; the service refuses it for tracks.
        return open_session(ZenohConfig(connect=list(connect), listen=list(listen), shared_memory=True))
    except Exception as e:  # ValueError from open_session; zenoh.ZError when the config refuses an endpoint
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        text = re.sub(r" at /\S+?\.rs:\d+\.?", "", text)  # Rust source locations say nothing to a user
        if m := re.search(r'msg: "([^"]*)"', text):
            text = m.group(1)
        if not text.startswith("cannot open Zenoh session"):
            text = f"cannot open Zenoh session (listen {list(listen)}, connect {list(connect)}): {text}"
        raise ValueError(text) from None
