"""Camera worker benchmark: tracker frames/s and per-frame latency at 640×480. Prints figures; never asserts.

    python bench/camera.py [--frames 300] [--repeat 3] [--max-tracks 180] [--redetect-fraction 0.85]

The scene is a large seeded multi-scale texture, panned, zoomed and rolled a little by warpAffine each frame
(forward flight over ground texture, roughly). Per frame the worker's path is timed from having the image to
the FeatureTracks message handed to Zenoh (tracker step with forward–backward LK, re-detection when needed,
undistortion, encode_tracks, put on a publisher with a subscriber in another session over loopback TCP); the
subscriber's receive time gives the latency to the consumer as well. Baselines measured in the same run, on
the same frames and points: cv2.calcOpticalFlowPyrLK alone (one forward pass), and one full-frame
goodFeaturesToTrack (what a re-detection costs).

The figures are wanted at 150–200 tracks per frame. The worker's default tracker (config/camera.toml:
max_tracks 180, re-detection when fewer than 60% survive) holds 108–196 on this scene (median 148), so the bench
re-detects below 85% (``--redetect-fraction``) and holds 153–205 (median 174); everything else is the default.
The track counts are printed with the figures.
"""

from __future__ import annotations

import argparse
import platform
import socket
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

W, H = 640, 480
MAX_TRACKS = 180  # the worker's default
REDETECT_FRACTION = 0.85  # the worker's default is 0.6: see the module docstring


def tracker_config(max_tracks: int = MAX_TRACKS, redetect_fraction: float = REDETECT_FRACTION):
    """The worker's default TrackerConfig with the bench's track budget."""
    from companion.camera.tracker import TrackerConfig

    return TrackerConfig(max_tracks=max_tracks, redetect_fraction=redetect_fraction)


def scene(n_frames: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    big = np.zeros((1600, 2200), np.float32)
    for sigma, weight in ((1.5, 0.5), (4.0, 1.0), (12.0, 1.5)):
        big += weight * cv2.GaussianBlur(rng.normal(size=big.shape).astype(np.float32), (0, 0), sigma) * sigma
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    frames = []
    for i in range(n_frames):
        scale = 1.0 + 0.0015 * i  # approaching the ground: zoom in
        angle = 2.0 * np.sin(i / 40.0)  # a gentle roll [deg]
        cx, cy = 500.0 + 3.0 * i, 800.0 + 0.5 * i  # pan 3 px/frame
        M = cv2.getRotationMatrix2D((cx, cy), angle, scale)
        M[:, 2] += (W / 2 - cx, H / 2 - cy)
        frames.append(cv2.warpAffine(big, M, (W, H), flags=cv2.INTER_LINEAR))
    return frames


def run_pipeline(frames: list[np.ndarray], pub, received: dict[int, int], cfg) -> dict:
    from companion.adapters.tracks_codec import encode_tracks
    from companion.camera.model import CameraModel
    from companion.camera.tracker import Tracker

    model = CameraModel()
    tr = Tracker(model, cfg)
    lat_ns, n_tracks, lk_inputs = [], [], []
    t_start, c_start = time.perf_counter(), time.process_time()
    for seq, img in enumerate(frames):
        t0 = time.monotonic_ns()  # having the image
        lk_inputs.append(tr._px.copy())  # the points LK gets this frame (for the baseline)
        res = tr.step(img)
        msg = encode_tracks(
            1000 * seq,
            res.ids,
            res.uv,
            model.sigma_px,
            model.fx_px,
            model.fy_px,
            seq,
            source="bench",
            capture_mono_ns=t0,
        )
        pub.put(msg)
        lat_ns.append(time.monotonic_ns() - t0)
        n_tracks.append(len(res.ids))
    wall = time.perf_counter() - t_start
    cpu = time.process_time() - c_start
    return {
        "wall": wall,
        "cpu": cpu,
        "lat_ns": np.array(lat_ns),
        "tracks": np.array(n_tracks),
        "lk_inputs": lk_inputs,
    }


def baseline_lk(frames: list[np.ndarray], lk_inputs: list[np.ndarray], c) -> tuple[float, float]:
    """Wall-clock and CPU time [s] of one forward calcOpticalFlowPyrLK per frame on the worker's points."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, c.lk_iterations, c.lk_epsilon_px)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, len(frames)):
        p = lk_inputs[i]
        if len(p):
            cv2.calcOpticalFlowPyrLK(
                frames[i - 1],
                frames[i],
                p.reshape(-1, 1, 2),
                None,
                winSize=(c.lk_window_px,) * 2,
                maxLevel=c.lk_levels,
                criteria=crit,
            )
    return time.perf_counter() - t0, time.process_time() - c0


def baseline_gftt(frames: list[np.ndarray], c) -> float:
    t0 = time.perf_counter()
    some = frames[:50]
    for img in some:
        cv2.goodFeaturesToTrack(img, 0, c.quality_level, c.min_distance_px, blockSize=c.block_size_px)
    return (time.perf_counter() - t0) / len(some)


def bench(
    n_frames: int = 300, repeat: int = 3, max_tracks: int = MAX_TRACKS, redetect_fraction: float = REDETECT_FRACTION
) -> dict:
    """The worker path over ``n_frames`` frames, best of ``repeat``, and the two OpenCV baselines, as a dict."""
    import zenoh

    from companion.adapters.zenoh_io import ZenohConfig, open_session, tracks_key
    from sitl.procs import free_port

    cfg = tracker_config(max_tracks, redetect_fraction)
    frames = scene(n_frames)
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    pub_s = open_session(ZenohConfig(listen=[ep]))
    try:
        sub_s = open_session(ZenohConfig(connect=[ep]))
        try:
            received: dict[int, int] = {}
            lock = threading.Lock()

            def on_sample(sample: zenoh.Sample) -> None:
                from companion.proto import tracks_pb2

                now = time.monotonic_ns()
                m = tracks_pb2.FeatureTracks.FromString(sample.payload.to_bytes())
                with lock:
                    received[m.seq] = now - m.capture_mono_ns

            sub = sub_s.declare_subscriber(tracks_key("bench"), on_sample)
            pub = pub_s.declare_publisher(
                tracks_key("bench"), congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH
            )
            deadline = time.monotonic() + 5
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)

            best, best_cpu = None, float("inf")
            for _ in range(max(1, repeat)):
                with lock:
                    received.clear()
                r = run_pipeline(frames, pub, received, cfg)
                time.sleep(0.2)
                with lock:
                    r["recv_ns"] = np.array(list(received.values()))
                best_cpu = min(best_cpu, r["cpu"])
                if best is None or r["wall"] < best["wall"]:
                    best = r
            assert best is not None
            sub.undeclare()
            pub.undeclare()
        finally:
            sub_s.close()
    finally:
        pub_s.close()
    lk = [baseline_lk(frames, best["lk_inputs"], cfg) for _ in range(max(1, repeat))]
    lk_s, lk_cpu_s = min(x[0] for x in lk), min(x[1] for x in lk)
    gftt_s = baseline_gftt(frames, cfg)

    n = len(frames)
    lat = best["lat_ns"] / 1e6
    recv = best["recv_ns"] / 1e6
    t = best["tracks"]
    return {
        "frames": n,
        "width": W,
        "height": H,
        "repeat": repeat,
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "frames_per_s": n / best["wall"],
        "ms_per_frame": best["wall"] / n * 1e3,
        "cpu_ms_per_frame": best_cpu / n * 1e3,  # all threads: OpenCV's and the two Zenoh sessions'
        "frames_per_cpu_s": n / best_cpu,
        "max_tracks": cfg.max_tracks,
        "redetect_fraction": cfg.redetect_fraction,
        "tracks_median": float(np.median(t)),
        "tracks_min": int(t.min()),
        "tracks_max": int(t.max()),
        "published_latency_ms": {
            "median": float(np.median(lat)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()),
        },
        "received_latency_ms": {
            "median": float(np.median(recv)) if len(recv) else None,
            "p99": float(np.percentile(recv, 99)) if len(recv) else None,
            "received": len(recv),
        },
        "lk_forward_ms_per_frame": lk_s / max(n - 1, 1) * 1e3,
        "lk_forward_frames_per_s": max(n - 1, 1) / lk_s,
        "lk_forward_cpu_ms_per_frame": lk_cpu_s / max(n - 1, 1) * 1e3,
        "lk_forward_frames_per_cpu_s": max(n - 1, 1) / lk_cpu_s,
        "gftt_ms": gftt_s * 1e3,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--max-tracks", type=int, default=MAX_TRACKS, help="tracker max_tracks")
    ap.add_argument("--redetect-fraction", type=float, default=REDETECT_FRACTION, help="tracker redetect_fraction")
    args = ap.parse_args()
    r = bench(args.frames, args.repeat, args.max_tracks, args.redetect_fraction)
    n, per_frame, lat, recv = r["frames"], r["ms_per_frame"], r["published_latency_ms"], r["received_latency_ms"]
    print(
        f"camera bench: {n} frames {W}x{H}, best of {args.repeat}; {platform.machine()}, "
        f"{platform.python_implementation()} {platform.python_version()}, OpenCV {r['opencv']}, "
        f"{r['opencv_threads']} OpenCV threads"
    )
    print(
        f"  tracks per frame: median {r['tracks_median']:.0f}, min {r['tracks_min']}, max {r['tracks_max']} "
        f"(max_tracks {r['max_tracks']}, re-detection below {r['redetect_fraction']:.0%})"
    )
    print(
        f"  worker path (track + FB + redetect + undistort + encode + put): {r['frames_per_s']:.0f} frames/s, "
        f"{per_frame:.2f} ms/frame ({r['cpu_ms_per_frame']:.2f} ms CPU, all threads)"
    )
    print(f"  latency image → published: median {lat['median']:.2f}, p99 {lat['p99']:.2f}, max {lat['max']:.2f} ms")
    if recv["received"]:
        print(
            f"  latency image → received by a subscriber (other session, loopback TCP): median "
            f"{recv['median']:.2f} ms, p99 {recv['p99']:.2f} ms ({recv['received']}/{n} received)"
        )
    lk_ms = r["lk_forward_ms_per_frame"]
    print(
        f"  baseline, same run: calcOpticalFlowPyrLK alone (forward, same points): {lk_ms:.2f} ms/frame; "
        f"the whole path is {per_frame / lk_ms:.1f}× that (backward pass, checks, re-detection, undistortion, "
        f"encoding, publishing)"
    )
    print(f"  one full-frame goodFeaturesToTrack (a re-detection): {r['gftt_ms']:.2f} ms")


if __name__ == "__main__":
    main()
