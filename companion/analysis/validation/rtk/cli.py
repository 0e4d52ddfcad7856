"""The side-by-side table, the whole validation (:func:`validate`) and ``companion validate rtk``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.analysis import report
from companion.analysis.data import paths, rtk_drive
from companion.analysis.validation.parser import OneLineParser, data_dir
from companion.outdir import make_out_dir

from .inputs import (
    DATASET,
    DEFAULT_CONFIG,
    SETTLE_S,
    DriveGeometry,
    DriveInputs,
    GpsDegradation,
    build_inputs,
    load_filter_config,
    single_threaded_blas,
)
from .peer import run_pyins
from .plots import write_plots
from .run import Track, run_ours
from .scoring import Errors, data_checks, evaluate, track_errors

TABLE_ROWS = [
    ("outage-end horizontal RMS [m]", ("outage_end", "horizontal_rms_m"), "{:.2f}"),
    ("outage-end horizontal max [m]", ("outage_end", "horizontal_max_m"), "{:.2f}"),
    ("outage-end vertical RMS [m]", ("outage_end", "vertical_rms_m"), "{:.2f}"),
    ("outage-end vertical max [m]", ("outage_end", "vertical_max_m"), "{:.2f}"),
    ("outage-end position ANEES (3 dof)", ("outage_end", "anees_pos"), "{:.2f}"),
    ("position RMS with GPS, horiz. [m]", ("aided", "horizontal_pos_rms_m"), "{:.2f}"),
    ("velocity RMS horizontal [m/s]", ("velocity", "horizontal_rms_mps"), "{:.3f}"),
    ("velocity RMS vertical [m/s]", ("velocity", "vertical_rms_mps"), "{:.3f}"),
    ("velocity RMS with GPS, horiz. [m/s]", ("velocity", "horizontal_rms_with_gps_mps"), "{:.3f}"),
    ("velocity ANEES (3 dof)", ("velocity", "anees_vel"), "{:.2f}"),
    ("heading − COG mean [deg]", ("heading", "minus_cog_mean_deg"), "{:+.2f}"),
    ("heading − COG RMS [deg]", ("heading", "minus_cog_rms_deg"), "{:.2f}"),
    ("heading σ median [deg]", ("heading", "sd_median_deg"), "{:.2f}"),
    ("heading NEES vs COG", ("heading", "nees_vs_cog"), "{:.2f}"),
    ("filter run time [s]", ("run_time_s",), "{:.2f}"),
]


def format_table(results: dict[str, dict[str, Any]]) -> str:
    """A compact side-by-side table of the filters' figures (one column per filter)."""
    names = list(results)
    lines = [f"{'':36s}" + "".join(f"{n:>10s}" for n in names)]
    for label, keys, fmt in TABLE_ROWS:
        cells = []
        for n in names:
            v: Any = results[n]
            for key in keys:
                v = v[key]
            cells.append(f"{fmt.format(v):>10s}")
        lines.append(f"{label:36s}" + "".join(cells))
    if "ours" in results and "pyins" in results:
        r = results["pyins"]["run_time_s"] / results["ours"]["run_time_s"]
        lines.append(f"{'run time ratio pyins / ours':36s}{r:>10.2f}")
    return "\n".join(lines)


@dataclass
class ValidationResult:
    metrics: dict[str, Any]
    inputs: DriveInputs
    tracks: list[Track]
    errors: list[Errors]


def validate(
    data_dir: Path | None = None,
    seed: int = 0,
    duration_s: float | None = None,
    peer: bool = True,
    config_path: Path | None = DEFAULT_CONFIG,
    geometry: DriveGeometry | None = None,
    degradation: GpsDegradation | None = None,
    pos_log: rtk_drive.PosLog | None = None,
    imu_log: rtk_drive.ImuLog | None = None,
) -> ValidationResult:
    """Load (or take) the logs, build the inputs, run ours and (``peer``) pyins, evaluate both."""
    geometry = geometry or DriveGeometry()
    data_dir = Path(data_dir) if data_dir is not None else paths.dataset_dir(DATASET)
    imu = imu_log if imu_log is not None else rtk_drive.load_imu(Path(data_dir) / "imu_1934.csv")
    pos = pos_log if pos_log is not None else rtk_drive.load_pos(Path(data_dir) / "gnss_1934_sf.pos")
    inp = build_inputs(imu, pos, geometry, degradation, seed, duration_s)
    cfg = load_filter_config(config_path, geometry.lever_arm_b_m)
    with single_threaded_blas() as n_blas:
        ours, init = run_ours(inp, cfg)
        tracks = [ours]
        if peer:
            tracks.append(run_pyins(inp, cfg, init))
    t_start = init.nav.time_s + SETTLE_S
    results = {tr.name: evaluate(tr, inp, t_start) for tr in tracks}
    errors = [track_errors(tr, inp) for tr in tracks]
    deg = inp.degradation
    metrics: dict[str, Any] = {
        "dataset": "rtklibexplorer/GNSS_IMU drive_0708",
        "seed": seed,
        "duration_s": float(inp.imu_t_s[-1]),
        "t0_gpst_s": inp.t0_gpst_s,
        "filters_start_s": init.nav.time_s,
        "statistics_from_s": t_start,
        "geometry": {
            **{k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(geometry).items()},
            "C_imu_b": geometry.C_imu_b.round(6).tolist(),
            "lever_arm_b_m": geometry.lever_arm_b_m.tolist(),
        },
        "gps_degradation": dataclasses.asdict(deg),
        "outages": [[o.start_s, o.end_s] for o in inp.outages],
        "fixes": len(inp.fixes),
        "reference_epochs": len(inp.reference.t_s),
        "filter_config": str(config_path) if config_path else "service defaults",
        "filter_imu_noise": dataclasses.asdict(cfg.imu),
        "filter_init_sigma": dataclasses.asdict(cfg.init),
        "blas_libraries_limited_to_one_thread": n_blas,
        "data_checks": data_checks(imu, pos, geometry),
        "results": results,
    }
    if peer:
        metrics["run_time_ratio_pyins_over_ours"] = results["pyins"]["run_time_s"] / results["ours"]["run_time_s"]
    return ValidationResult(metrics, inp, tracks, errors)


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="companion validate rtk",
        description="GPS/INS on the rtklibexplorer car drive: our filter and pyins on the same degraded GPS "
        "(1 Hz, σ 1.5 m, 15 s outages every 60 s), scored against the withheld RTK fixes.",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory (metrics.json and PNG plots)")
    p.add_argument("--seed", type=int, default=0, help="seed of the GPS degradation (default 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="use the first S seconds of the drive")
    p.add_argument("--no-peer", action="store_true", help="run our filter only (pyins not needed)")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help=f"filter settings (default {DEFAULT_CONFIG})")
    p.add_argument("--data", type=Path, default=None, help="the recording (default: `companion data where`)")
    p.add_argument("--report", type=Path, default=None, metavar="DIR",
                   help="also write a self-contained HTML page of the run (metrics, figures) into DIR")  # fmt: skip
    return p


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def main(argv: list[str] | None = None) -> int:
    """``companion validate rtk``: run, write ``metrics.json`` and the plots into ``--out``, print the table."""
    args = _parser().parse_args(argv)
    prog = "companion validate rtk"
    if args.duration is not None and not args.duration > 0:
        print(f"{prog}: error: --duration must be positive", file=sys.stderr)
        return 2
    args.data = data_dir(args.data, DATASET, ("imu_1934.csv", "imu_1934.csv.tag", "gnss_1934_sf.pos"), prog)
    if args.data is None:
        return 2
    if args.config is not None and not args.config.is_file():
        print(f"{prog}: error: config file not found: {args.config}", file=sys.stderr)
        return 2
    if not args.no_peer:
        try:
            import pyins  # noqa: F401
        except ImportError:
            print(f"{prog}: error: pyins is not installed (pip install python-ins), or use --no-peer", file=sys.stderr)
            return 2
    if not make_out_dir(args.out, prog):
        return 2
    from companion.onboard.config import ConfigError

    try:
        res = validate(args.data, args.seed, args.duration, not args.no_peer, args.config)
    except ConfigError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    (args.out / "metrics.json").write_text(json.dumps(res.metrics, indent=2, default=_json_default) + "\n")
    plots = write_plots(args.out, res.inputs, res.tracks, res.errors)
    m = res.metrics
    print(
        f"car drive {m['duration_s']:.0f} s, seed {m['seed']}: {m['fixes']} fixes at 1 Hz, {len(m['outages'])} "
        f"outages of {res.inputs.degradation.outage_s:.0f} s, filters from {m['filters_start_s']:.1f} s"
    )
    print(format_table(m["results"]))
    print(f"wrote {args.out / 'metrics.json'}, " + ", ".join(str(p) for p in plots))
    if args.report is not None:
        title = "companion validate rtk: the rtklibexplorer car drive"
        facts = [("data", str(args.data)), ("seed", args.seed)]
        page = report.metrics_report(args.report, "validate_rtk", title, m, plots, facts=facts,
                                     text=format_table(m["results"]))
        print(f"wrote {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
