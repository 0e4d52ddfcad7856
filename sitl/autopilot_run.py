"""The ``companion-sitl`` stream command: the mock autopilot on a link until the flight ends or a signal, its score
as JSON and a summary (:func:`summary_lines`), the error samples as CSV (``--trace``)."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from . import mavlink_io as mio
from .autopilot import MockAutopilot
from .autopilot_score import CAMERA_OFF
from .scenarios import make_scenario

if TYPE_CHECKING:
    from .camera_stream import CameraStream
    from .trajectory import Truth
def write_trace(path: str, series: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """``--trace``: every error sample against truth as CSV rows ``quantity,t_s,error`` (deg, m, m/s)."""
    with open(path, "w", encoding="utf-8") as f:
        f.write("quantity,t_s,error\n")
        for name, (t, e) in series.items():
            f.writelines(f"{name},{ti:.4f},{ei:.5g}\n" for ti, ei in zip(t.tolist(), e.tolist(), strict=True))


def _fmt(x: float | None, unit: str, digits: int = 2) -> str:
    return "—" if x is None else f"{x:.{digits}f}{unit}"


def summary_lines(r: dict[str, Any]) -> list[str]:
    a, lat = r["attitude"], r["latency_ms"]
    rx = ", ".join(f"{k} {v}" for k, v in sorted(r["received"].items())) or "nothing"
    lines = [
        f"{r['scenario']} seed {r['seed']}: {r['duration_s']:.1f} s sim in {r['wall_s']:.1f} s wall; received {rx}",
        f"  attitude RMS over t ≥ {r['score_after_s']:g} s: roll {_fmt(a['roll_rms_deg'], '°')} "
        f"pitch {_fmt(a['pitch_rms_deg'], '°')} yaw {_fmt(a['yaw_rms_deg'], '°')} "
        f"(max |yaw| {_fmt(a['yaw_abs_max_deg'], '°')})",
        f"  velocity RMS {_fmt(r['velocity_rms_mps'], ' m/s', 3)}, position RMS {_fmt(r['position_rms_m'], ' m')}, "
        f"latency median {_fmt(lat['median'], ' ms', 1)} p99 {_fmt(lat['p99'], ' ms', 1)}",
    ]
    cam = r.get("camera") or CAMERA_OFF
    if cam["mode"] != "off":
        ms = cam["render_ms"] or {}
        render = f", render median {_fmt(ms.get('median'), ' ms', 1)} p99 {_fmt(ms.get('p99'), ' ms', 1)}" if ms else ""
        lines.append(f"  camera {cam['mode']}: {cam['published']} published on {cam['key']} at {cam['rate_hz']:g} Hz"
                     f"{render}")  # fmt: skip
    return lines


def run(args: argparse.Namespace) -> int:
    """The ``companion-sitl`` stream: 0 when estimates came back, 1 when none did, 2 for a bad link or Zenoh."""
    sysid = getattr(args, "sysid", mio.SYSID)
    try:
        conn = mio.open_link(args.link, args.baud, sysid)
    except mio.LinkError as e:
        print(f"companion-sitl: error: {e}", file=sys.stderr)
        return 2
    kw: dict[str, Any] = {"imu": {"rate_hz": float(args.imu_rate)}}
    if args.duration is not None:
        kw["duration_s"] = args.duration
    if getattr(args, "imu_profile", None):
        kw["imu_profile"] = args.imu_profile
    scenario = make_scenario(args.scenario, **kw)
    links = [conn]  # link_drop reopens: the last one is closed at the end

    def reopen() -> mio.Link:
        links.append(mio.open_link(args.link, args.baud, sysid))
        return links[-1]

    with contextlib.ExitStack() as stack:
        stack.callback(lambda: links[-1].close())  # runs last: the link outlives the camera and its session
        camera: Callable[[Truth], CameraStream] | None = None
        mode = getattr(args, "camera", "off")
        if mode != "off":  # no Zenoh at all without a camera
            from .camera_stream import CameraStream, open_zenoh

            try:
                session = open_zenoh(args.zenoh_connect, args.zenoh_listen)
            except ValueError as e:
                print(f"companion-sitl: error: {e}", file=sys.stderr)
                return 2
            cams: list[CameraStream] = []
            # An open session with callbacks can hang the exit; zenoh_restart may have replaced the first one.
            stack.callback(lambda: (cams[0].session if cams else session).close())

            def make_camera(truth: Truth) -> CameraStream:
                cam = CameraStream(session, scenario, args.seed, truth, mode, args.vehicle, args.camera_rate,
                                   reopen=lambda: open_zenoh(args.zenoh_connect, args.zenoh_listen))  # fmt: skip
                cams.append(cam)
                stack.callback(cam.close)  # before the session
                return cam

            camera = make_camera

        ap = MockAutopilot(
            conn, scenario, args.seed, speedup=args.speedup, imu_msg=args.imu_msg,
            autopilot=args.autopilot, faults=args.fault or (),
            score_after_s=args.score_after, wait_for_peer=mio.needs_peer(args.link), camera=camera, reopen=reopen,
        )  # fmt: skip
        previous = {sig: signal.signal(sig, lambda *_: ap.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            result = ap.run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    if args.score:
        with open(args.score, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=2)
    if getattr(args, "trace", None):
        write_trace(args.trace, ap.error_series)
    for line in summary_lines(result):
        print(line, flush=True)
    if not result["estimates"]:
        print("companion-sitl: no estimate arrived", file=sys.stderr)
        return 1
    return 0
