"""`companion replay LOG`'s command: arguments to a :class:`companion.record.replay.Replayer`, its summary, CSV and
figures written, the exit status (0; 2 refused; 3 cut off)."""

from __future__ import annotations

import logging
import math
import sys
from pathlib import Path

import numpy as np

from companion.extras import require
from companion.onboard.config import load_config, validate
from companion.record.recover import same_file
from companion.record.replay import EXIT_REFUSED, EXIT_TRUNCATED, Replayer
from companion.record.replay_batch import LOG_SUFFIXES, BatchOptions, find_logs, run_batch
from companion.record.replay_logs import ReplayError
from companion.record.replay_summary import HeldWarnings, hz_text, reference_difference, summary_lines, write_csv

# What only a replay of one log writes or does: refused in a batch
SINGLE_ONLY = {"tracks": "--tracks", "out": "--out", "csv": "--csv", "plot": "--plot", "report": "--report",
               "foxglove": "--foxglove", "speed": "--speed"}  # fmt: skip


def run_replay(args) -> int:
    logs = list(args.log) if isinstance(args.log, list | tuple) else [args.log]
    batch = (len(logs) > 1 or Path(logs[0]).is_dir() or args.jobs != 1 or args.cluster is not None
             or args.summary_csv is not None or args.summary_json is not None)  # fmt: skip
    if batch:
        given = [flag for key, flag in SINGLE_ONLY.items() if getattr(args, key, None) is not None]
        if given:
            print(f"companion: error: {', '.join(given)}: for one LOG only, not a batch", file=sys.stderr)
            return EXIT_REFUSED
        if args.jobs < 1:
            print("companion: error: --jobs must be at least 1", file=sys.stderr)
            return EXIT_REFUSED
        if (args.jobs > 1 or args.cluster) and not require("--jobs / --cluster", "distributed"):
            return EXIT_REFUSED
    path = Path(logs[0])
    try:
        cfg = load_config(args.config, getattr(args, "imu_profile", None))
    except ValueError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    if args.imu_message:
        cfg.imu.message = args.imu_message
        try:
            validate(cfg)
        except ValueError as e:  # ConfigError, naming imu.message and what it may be
            print(f"companion: error: --imu-message: {e}", file=sys.stderr)
            return EXIT_REFUSED
    if batch:
        found = find_logs(logs)
        if not found:
            print(f"companion: error: no logs ({', '.join(LOG_SUFFIXES)}) in {', '.join(logs)}", file=sys.stderr)
            return EXIT_REFUSED
        opts = BatchOptions(cfg, config_given=args.config is not None, imu_instance=args.imu_instance,
                            allow_slow_imu=args.allow_slow_imu, compare_after_s=args.compare_after,
                            compare_until_s=args.compare_until)  # fmt: skip
        return run_batch(args, found, opts)
    port = getattr(args, "foxglove", None) or 0
    speed = getattr(args, "speed", None)
    if speed is None:
        speed = 1.0 if port else 0.0  # a live view is watched in real time unless --speed says otherwise
    if not 0 <= port <= 65535 or not speed >= 0:
        print("companion: error: --foxglove PORT must be 1..65535 and --speed X at least 0", file=sys.stderr)
        return EXIT_REFUSED
    r = Replayer(cfg, allow_slow_imu=args.allow_slow_imu, progress=not args.quiet,
                 out_mcap=Path(args.out) if args.out else None, imu_instance=args.imu_instance,
                 config_given=args.config is not None, foxglove_port=port, speed=speed)  # fmt: skip
    pace = "as fast as it can" if speed == 0 or math.isinf(speed) else f"at {speed:g}× real time"
    r.on_server = lambda p: print(f"live Foxglove view on ws://127.0.0.1:{p}, replaying {pace}", file=sys.stderr,
                                  flush=True)  # fmt: skip
    if args.csv:
        for given in (logs[0], args.tracks):
            if given and same_file(Path(given), Path(args.csv)):
                print(f"companion: error: --csv {args.csv} is the input {given} itself; give another output",
                      file=sys.stderr)  # fmt: skip
                return EXIT_REFUSED
    if args.plot and not require("--plot", "matplotlib"):
        return EXIT_REFUSED
    if getattr(args, "report", None) and not require("--report", "matplotlib"):
        return EXIT_REFUSED
    held = HeldWarnings()
    root = logging.getLogger()
    root.addHandler(held)
    try:
        res = r.run(path, Path(args.tracks) if args.tracks else None)
    except ReplayError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    finally:
        root.removeHandler(held)
    for line in held.lines[:20]:
        print(f"companion: {line}", file=sys.stderr)
    if len(held.lines) > 20:
        print(f"companion: ... and {len(held.lines) - 20} more warnings", file=sys.stderr)
    summary = summary_lines(res, path)
    for line in summary:
        print(line)
    min_rate = r.cfg.imu.min_rate_hz  # an MCAP recording brings its own configuration
    degraded = None
    if args.allow_slow_imu and not res.imu.hz >= min_rate:
        degraded = f"IMU at {hz_text(res.imu)} is below {min_rate:.0f} Hz; estimates are not trustworthy"
        print(f"  DEGRADED: {degraded}")
    references = {name: reference_difference(res, name, args.compare_after, args.compare_until)
                  for name in res.reference}  # fmt: skip
    for name, d in references.items():
        if d:
            parts = [
                f"{a} {d[a + '_rms_deg']:.2f}° RMS ({d[a + '_max_deg']:.2f}° max)" for a in ("roll", "pitch", "yaw")
            ]
            span = f"{args.compare_after:.0f} s after the heading was known" + (
                f" to t = {args.compare_until:.0f} s" if math.isfinite(args.compare_until) else ""
            )
            tx, ty = np.degrees(res.reference_trim_rad)
            trim = f" (its AHRS_TRIM {tx:.2f}°/{ty:.2f}° added back)" if tx or ty else ""
            print(f"  vs {name}{trim}, {span}: " + ", ".join(parts))
    if args.csv:
        write_csv(Path(args.csv), res)
        print(f"  wrote {args.csv}")
    if args.plot:
        from companion.analysis.replay_plots import plot_all

        files = plot_all(res, Path(args.plot), args.compare_after, path.name, degraded)
        print(f"  wrote {len(files)} figures to {args.plot}")
    if getattr(args, "report", None):
        from companion.analysis.report import replay_report

        page = replay_report(res, path, Path(args.report), summary=summary, references=references,
                             compare_after=args.compare_after, degraded=degraded)  # fmt: skip
        print(f"  wrote {page}")
    if res.truncated:  # last, after everything was written: one line, and a status scripts can tell apart
        print(f"companion: error: {path}: {res.truncated}", file=sys.stderr)
        return EXIT_TRUNCATED
    return 0
