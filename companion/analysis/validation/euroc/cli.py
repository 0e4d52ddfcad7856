"""The whole validation (:func:`run_validation`), its table and ``companion validate euroc``."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from companion.analysis import report
from companion.analysis.validation.parser import OneLineParser, data_dir
from companion.outdir import make_out_dir

from .data import (
    DATASET,
    GPS_RATE_HZ,
    GPS_SIGMA_POS_M,
    GPS_SIGMA_VEL_MPS,
    HEADING_RMS_BAR_DEG,
    INITIAL_YAW_ERROR_DEG,
    INITIAL_YAW_SIGMA_RAD,
    ORIGIN_ALT_M,
    ORIGIN_LAT_DEG,
    ORIGIN_LON_DEG,
    PIXEL_SIGMA_PX,
    SCORE_AFTER_S,
    VISION_MIN_BASELINE_M,
    load_sequence,
)
from .frames import run_real_frames
from .peer import run_pyins
from .plots import plot_nees, plot_run
from .run import run_navigator, validation_config
from .scoring import monte_carlo_anees, summarize
from .synthesis import room_landmarks, synthesize_gps, synthesize_tracks


def generators(seed: int) -> dict[str, np.random.Generator]:
    names = ("gps", "landmarks", "pixels", "initial", "real_gps")
    return {n: np.random.default_rng(np.random.SeedSequence([seed, i])) for i, n in enumerate(names)}


VISION_MODES = ("pair", "window")  # the single keyframe pair (the paper's), the sliding window of clones


def vision_run_name(mode: str) -> str:
    """The results row of our filter with vision in ``mode`` ("ours, vision" is the pair's, as it always was)."""
    return "ours, vision" if mode == "pair" else f"ours, vision ({mode})"


def run_validation(
    out: Path,
    seed: int = 0,
    duration_s: float | None = None,
    peer: bool = True,
    runs: int = 1,
    data_dir: Path | None = None,
    progress: bool = True,
    modes: tuple[str, ...] = VISION_MODES,
) -> dict:
    """Everything the command reports: writes ``metrics.json`` and the figures into ``out``. ``modes``: the
    vision modes flown, each on the same synthesized data (one results row and one Monte Carlo each)."""
    out.mkdir(parents=True, exist_ok=True)
    seq = load_sequence(data_dir)
    t_end = float(seq.t_s[-1]) if duration_s is None else min(float(duration_s), float(seq.t_s[-1]))
    log = print if progress else (lambda *a, **k: None)
    yaw0 = math.radians(INITIAL_YAW_ERROR_DEG)

    g = generators(seed)
    gps = synthesize_gps(seq, g["gps"], t_end)
    t0 = time.perf_counter()
    tracks = synthesize_tracks(seq, room_landmarks(g["landmarks"]), g["pixels"], t_end)
    synth_s = time.perf_counter() - t0
    n_tracks = [len(f.ids) for f in tracks.frames]
    log(f"synthesized {len(gps)} GPS fixes, {len(tracks.frames)} frames ({synth_s:.1f} s)")

    results = [
        run_navigator(seq, validation_config(seq, True, mode), gps, tracks.frames, t_end, yaw0, vision_run_name(mode))
        for mode in modes
    ]
    no_vision = validation_config(seq, False)
    results.append(run_navigator(seq, no_vision, gps, tracks.frames, t_end, yaw0, "ours, no vision"))
    log("ours: " + ", ".join(f"{r.name} {r.runtime_s:.1f} s" for r in results))
    if peer:
        for vel in (False, True):
            results.append(run_pyins(seq, validation_config(seq, False), gps, t_end, yaw0, vel))
            log(f"{results[-1].name}: {results[-1].runtime_s:.1f} s")

    mc_by_mode: dict[str, dict] = {}
    mc_nees: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if runs > 1:
        mc_results = {mode: [results[i]] for i, mode in enumerate(modes)}
        for k in range(1, runs):
            gk = generators(seed + k)
            yaw_k = float(gk["initial"].normal(0.0, INITIAL_YAW_SIGMA_RAD))
            gps_k = synthesize_gps(seq, gk["gps"], t_end)
            tr_k = synthesize_tracks(seq, room_landmarks(gk["landmarks"]), gk["pixels"], t_end)
            for mode in modes:
                cfg_k = validation_config(seq, True, mode)
                mc_results[mode].append(run_navigator(seq, cfg_k, gps_k, tr_k.frames, t_end, yaw_k, f"run {k}"))
            log(f"monte carlo run {k}/{runs - 1}: heading RMS "
                + ", ".join(f"{m} {summarize(mc_results[m][-1])['heading_rms_deg']:.2f}°" for m in modes))  # fmt: skip
        for mode, rs in mc_results.items():
            mc_by_mode[mode] = {"vision_mode": mode, **monte_carlo_anees(rs)}
            n = min(len(r.t) for r in rs)
            mc_nees[mode] = (rs[0].t[:n], np.mean([r.heading_nees[:n] for r in rs], axis=0))

    real = run_real_frames(seq, g["real_gps"], data_dir)
    real_vision = [s for s in real.statuses if s.source == "vision"]
    real_reasons: dict[str, int] = {}
    for s in real_vision:
        real_reasons[s.reason] = real_reasons.get(s.reason, 0) + 1
    real_attempts = [
        {"time_s": s.time_s, "reason": s.reason, **s.extra}
        for s in real_vision
        if s.reason not in ("keyframe", "waiting_baseline")
    ]

    summaries = [summarize(r) for r in results]
    metrics = {
        "dataset": "EuRoC MAV V1_01 (Vicon Room 1 01 easy)",
        "seed": seed,
        "duration_s": t_end,
        "score_after_s": SCORE_AFTER_S,
        "origin_deg_m": [ORIGIN_LAT_DEG, ORIGIN_LON_DEG, ORIGIN_ALT_M],
        "initial_yaw_error_deg": INITIAL_YAW_ERROR_DEG,
        "gps": {"rate_hz": GPS_RATE_HZ, "sigma_pos_m": GPS_SIGMA_POS_M, "sigma_vel_mps": GPS_SIGMA_VEL_MPS},
        "tracks": {
            "pixel_sigma_px": PIXEL_SIGMA_PX,
            "landmarks": len(tracks.landmarks_w),
            "per_frame_min_median_max": [int(np.min(n_tracks)), int(np.median(n_tracks)), int(np.max(n_tracks))],
            "synthesis_s": synth_s,
        },
        "heading_rms_bar_deg": HEADING_RMS_BAR_DEG,
        "vision_modes": list(modes),
        "bar_met": all(s["heading_rms_deg"] <= HEADING_RMS_BAR_DEG for s in summaries[: len(modes)]),
        "runs": summaries,
        # The first mode's Monte Carlo (the pair's by default), and every mode's.
        "monte_carlo": mc_by_mode.get(modes[0]) if mc_by_mode else None,
        "monte_carlo_by_mode": mc_by_mode or None,
        "real_frames": {
            "frames": sum(1 for s in real_vision),
            "fused": sum(1 for s in real_vision if s.fused),
            "reasons": real_reasons,
            "attempts": real_attempts,
            "min_baseline_m": VISION_MIN_BASELINE_M,
        },
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    for r in results:
        slug = r.name.replace(",", "").replace("(", "").replace(")", "").replace("+", "").replace(" ", "_")
        plot_run(r, out / f"{'_'.join(filter(None, slug.split('_')))}.png")
    for i, mode in enumerate(modes):
        name = "heading_nees.png" if i == 0 else f"heading_nees_{mode}.png"
        plot_nees(results[i], out / name, mc_by_mode.get(mode), mc_nees.get(mode))
    return metrics


def print_table(m: dict) -> None:
    print(
        f"EuRoC V1_01, real IMU, synthesized GPS (1 Hz, {GPS_SIGMA_POS_M} m) and cam0 tracks; "
        f"{m['duration_s']:.1f} s, scored after {m['score_after_s']:.0f} s, seed {m['seed']}"
    )
    hdr = f"  {'run':<34} {'heading':>8} {'roll':>7} {'pitch':>7} {'hdg NEES':>9} {'≤χ²95':>6} {'time':>7}"
    print(hdr)
    print(f"  {'':<34} {'RMS [°]':>8} {'RMS [°]':>7} {'RMS [°]':>7} {'mean':>9} {'frac':>6} {'[s]':>7}")
    for s in m["runs"]:
        print(
            f"  {s['name']:<34} {s['heading_rms_deg']:8.2f} {s['roll_rms_deg']:7.2f} {s['pitch_rms_deg']:7.2f} "
            f"{s['heading_nees_mean']:9.2f} {s['heading_nees_frac_below_chi2_95']:6.2f} {s['runtime_s']:7.1f}"
        )
    for mode, mc in (m.get("monte_carlo_by_mode") or {}).items():
        lo, hi = mc["heading_anees_bounds_95"]
        per_run = mc["heading_rms_deg_per_run"]
        print(
            f"  {mode}: heading ANEES over {mc['runs']} runs {mc['heading_anees']:.2f} (95% bounds [{lo:.2f}, "
            f"{hi:.2f}], {mc['heading_anees_frac_in_bounds']:.0%} of epochs inside); heading RMS median "
            f"{np.median(per_run):.2f}°, max {max(per_run):.2f}°; per run " + " ".join(f"{x:.2f}" for x in per_run)
        )
    rf = m["real_frames"]
    print(
        f"  real cam0 frames: {rf['frames']} vision records, {rf['fused']} fused; "
        + ", ".join(f"{k} {v}" for k, v in sorted(rf["reasons"].items()))
    )
    verdict = "met" if m["bar_met"] else "NOT met"
    bar, after = m["heading_rms_bar_deg"], m["score_after_s"]
    print(f"  bar: heading RMS with vision ≤ {bar:.1f}° after {after:.0f} s: {verdict}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output directory (metrics.json, figures)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthesized GPS, landmarks and pixel noise")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="use the first S seconds only")
    p.add_argument("--no-peer", action="store_true", help="do not run pyins")
    p.add_argument("--runs", type=int, default=1, help="Monte Carlo runs with vision for the heading ANEES")
    p.add_argument("--vision-mode", choices=(*VISION_MODES, "both"), default="both",
                   help="vision: the single keyframe pair, the window of clones, or both (default)")  # fmt: skip
    p.add_argument("--data", type=Path, default=None, help="the euroc_v1_01 folder (default: `companion data where`)")
    p.add_argument("--report", type=Path, default=None, metavar="DIR",
                   help="also write a self-contained HTML page of the run (metrics, figures) into DIR")  # fmt: skip


def run_args(args: argparse.Namespace) -> int:
    if args.duration is not None and args.duration <= SCORE_AFTER_S:
        print(f"companion: error: --duration must exceed {SCORE_AFTER_S:.0f} s (scored after)", file=sys.stderr)
        return 2
    if args.runs < 1:
        print("companion: error: --runs must be at least 1", file=sys.stderr)
        return 2
    args.data = data_dir(args.data, DATASET, ("imu0.csv",), "companion")
    if args.data is None:
        return 2
    if not make_out_dir(args.out):
        return 2
    peer = not args.no_peer
    if peer:
        try:
            import pyins  # noqa: F401
        except ImportError:
            print("companion: error: pyins (python-ins) is not installed; use --no-peer", file=sys.stderr)
            return 2
    modes = VISION_MODES if args.vision_mode == "both" else (args.vision_mode,)
    m = run_validation(args.out, args.seed, args.duration, peer, args.runs, args.data, modes=modes)
    print_table(m)
    print(f"wrote {args.out / 'metrics.json'} and figures")
    if getattr(args, "report", None) is not None:
        page = report.metrics_report(args.report, "validate_euroc", "companion validate euroc: EuRoC V1_01", m,
                                     sorted(args.out.glob("*.png")), facts=[("data", str(args.data)),
                                     ("seed", args.seed), ("runs", args.runs),
                                     ("vision modes", ", ".join(modes))])  # fmt: skip
        print(f"wrote {page}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(
        prog="companion validate euroc",
        description="Vision-aided INS on the real EuRoC V1_01 IMU with synthesized GPS and cam0 tracks: our filter "
        "with and without vision, pyins as peer, scored against the Vicon truth.",
    )
    add_arguments(p)
    return run_args(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
