"""`companion replay LOG... | DIR`: many logs, one summary row each (CSV, JSON, a table on stdout), replayed one after
another, on ``--jobs N`` local processes or on a Dask cluster (``--cluster``; :mod:`companion.analysis.parallel`).

Each log is replayed exactly as `companion replay LOG` replays it alone (the same :class:`Replayer`, a fresh copy of
the configuration). A log that cannot be replayed is a row with its status and error, never the end of the batch.
"""

from __future__ import annotations

import copy
import csv
import json
import logging
import math
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.analysis.parallel import ClusterError, describe, run_all
from companion.onboard.config import ServiceConfig
from companion.record.replay import Replayer
from companion.record.replay_logs import ReplayError, ReplayResult
from companion.record.replay_summary import HeldWarnings, aid_counts, reference_difference

LOG_SUFFIXES = (".tlog", ".bin", ".ulg", ".mcap")
SOURCES = ("gps_pos", "gps_vel", "vision")
# The reference a row is scored against, the first the log has: the simulator's truth, then the autopilot's own
REFERENCE_ORDER = ("SIMSTATE (truth)", "autopilot ATTITUDE", "autopilot ATT", "autopilot vehicle_attitude",
                   "autopilot AHRS2", "autopilot AHR2")  # fmt: skip
COLUMNS = [
    "file", "kind", "status", "error", "duration_s", "imu_samples", "imu_hz", "gps_messages", "estimates",
    *(f"{s}_{k}" for s in SOURCES for k in ("fused", "gated", "rejected")),
    "heading_source", "final_sd_roll_deg", "final_sd_pitch_deg", "final_sd_yaw_deg", "reference",
    "ref_roll_rms_deg", "ref_pitch_rms_deg", "ref_yaw_rms_deg", "warnings", "replay_s",
]  # fmt: skip
# status: ok; degraded (an IMU below imu.min_rate_hz, run with --allow-slow-imu); truncated (replayed to the cut);
# refused (what `companion replay LOG` refuses with exit status 2); error (anything else that stopped the replay)
FAILED = ("truncated", "refused", "error")
TIMING = ("replay_s",)  # the only columns that differ between two runs of the same batch


@dataclass(frozen=True)
class BatchOptions:
    """What every log of the batch is replayed with (sent to the workers with each log)."""

    cfg: ServiceConfig
    config_given: bool = False
    imu_instance: int | None = None  # None: a DataFlash log's IMU instances blended
    allow_slow_imu: bool = False
    compare_after_s: float = 60.0
    compare_until_s: float = math.inf


def find_logs(given: Iterable[str]) -> list[Path]:
    """Each LOG as given, and each DIR's logs (by suffix, recursively, sorted): a file named is always replayed, so
    a file that is no log becomes a row that says so."""
    out: list[Path] = []
    for g in given:
        p = Path(g)
        if p.is_dir():
            out.extend(sorted(f for f in p.rglob("*") if f.suffix.lower() in LOG_SUFFIXES and f.is_file()))
        else:
            out.append(p)
    return out


def replay_row(path: str, opts: BatchOptions) -> dict:
    """One log replayed into its summary row; every failure of the replay is the row's status and error."""
    row: dict = dict.fromkeys(COLUMNS)
    row.update(file=path, warnings=0)
    held = HeldWarnings()  # the service's own (a worker's scheduler logs are not the log's)
    root = logging.getLogger("companion")
    root.addHandler(held)
    t0 = time.perf_counter()
    try:
        r = Replayer(copy.deepcopy(opts.cfg), allow_slow_imu=opts.allow_slow_imu, progress=False,
                     imu_instance=opts.imu_instance, config_given=opts.config_given)  # fmt: skip
        res = r.run(Path(path))
        _fill(row, r, res, opts)
    except ReplayError as e:
        row.update(status="refused", error=str(e))
    except Exception as e:  # a bad log must not end the batch: its row says what stopped it
        row.update(status="error", error=f"{type(e).__name__}: {e}")
    finally:
        root.removeHandler(held)
    row["warnings"] = len(held.lines)
    row["replay_s"] = time.perf_counter() - t0
    return row


def _fill(row: dict, r: Replayer, res: ReplayResult, opts: BatchOptions) -> None:
    svc = res.service
    nav = svc.nav
    slow = not res.imu.hz >= r.cfg.imu.min_rate_hz
    row.update(kind=res.kind, status="truncated" if res.truncated else ("degraded" if slow else "ok"),
               error=res.truncated, duration_s=res.imu.span_s, imu_samples=res.imu.n, imu_hz=_finite(res.imu.hz),
               gps_messages=res.gps.n, estimates=len(res.estimates), heading_source=nav.heading.source)  # fmt: skip
    if slow and not res.truncated:
        row["error"] = f"IMU at {res.imu.hz:.1f} Hz, below {r.cfg.imu.min_rate_hz:.0f} Hz: estimates not trustworthy"
    for src, (fused, gated, rejected) in aid_counts(nav.counters, SOURCES).items():
        row.update({f"{src}_fused": fused, f"{src}_gated": gated, f"{src}_rejected": rejected})
    if res.estimates:
        sd = np.degrees(res.estimates[-1][1].sd_euler_rad)
        row.update(final_sd_roll_deg=float(sd[0]), final_sd_pitch_deg=float(sd[1]), final_sd_yaw_deg=float(sd[2]))
    name = next((n for n in REFERENCE_ORDER if n in res.reference), next(iter(sorted(res.reference)), None))
    d = reference_difference(res, name, opts.compare_after_s, opts.compare_until_s) if name else None
    if d:
        row.update(reference=name, ref_roll_rms_deg=d["roll_rms_deg"], ref_pitch_rms_deg=d["pitch_rms_deg"],
                   ref_yaw_rms_deg=d["yaw_rms_deg"])  # fmt: skip


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def run_batch_rows(paths: list[Path], opts: BatchOptions, jobs: int = 1, cluster: str | None = None,
                   progress: bool = False) -> list[dict]:  # fmt: skip
    """One row per log, in the order of ``paths``. A worker lost with its log (killed, out of memory) is that row's
    error too."""
    calls = [(str(p.resolve()) if p.exists() else str(p), opts) for p in paths]
    rows = []
    for (path, _), f in zip(calls, run_all(replay_row, calls, jobs, cluster, "replay" if progress else None),
                            strict=True):  # fmt: skip
        err = f.exception()
        if err is None:
            rows.append(f.result())
        else:
            rows.append(dict.fromkeys(COLUMNS) | {"file": path, "status": "error",
                                                  "error": f"{type(err).__name__}: {err}"})  # fmt: skip
    return rows


def write_rows_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, COLUMNS)
        w.writeheader()
        for row in rows:
            w.writerow({k: _cell(v) for k, v in row.items()})


def write_rows_json(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows, indent=1, allow_nan=False) + "\n")


def _cell(v: object) -> str:
    if v is None:
        return ""
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def table_lines(rows: list[dict]) -> list[str]:
    """The rows as a table for the terminal: one line per log, the error in full below a failed one."""

    def num(v: object, fmt: str) -> str:
        return "–" if v is None else format(v, fmt)

    lines = [f"{'file':<32} {'status':<9} {'dur s':>7} {'IMU':>8} {'est':>6} {'gated p/v/vis':>14} "
             f"{'σ yaw°':>7} {'Δyaw° RMS':>9}"]  # fmt: skip
    for r in rows:
        name = Path(r["file"]).name
        gated = "/".join(num(r[f"{s}_gated"], "d") for s in SOURCES)
        lines.append(f"{name[-32:]:<32} {r['status']:<9} {num(r['duration_s'], '.1f'):>7} "
                     f"{num(r['imu_samples'], 'd'):>8} {num(r['estimates'], 'd'):>6} {gated:>14} "
                     f"{num(r['final_sd_yaw_deg'], '.2f'):>7} {num(r['ref_yaw_rms_deg'], '.2f'):>9}")  # fmt: skip
        if r["error"] and r["status"] != "ok":
            lines.append(f"  {r['status']}: {r['error']}")
    return lines


def run_batch(args, logs: list[Path], opts: BatchOptions) -> int:
    """The batch command: the rows replayed, printed and written; exit status 0 when every log was replayed whole
    (degraded included), 1 when a row is truncated, refused or failed, 2 when the batch cannot run at all."""
    jobs, cluster = args.jobs, args.cluster
    t0 = time.perf_counter()
    try:
        rows = run_batch_rows(logs, opts, jobs, cluster, progress=not args.quiet)
    except ClusterError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    for line in table_lines(rows):
        print(line)
    bad = sum(r["status"] in FAILED for r in rows)
    print(f"{len(rows)} logs replayed {describe(jobs, cluster)} in {wall:.1f} s; {len(rows) - bad} replayed whole, "
          f"{bad} truncated, refused or failed")  # fmt: skip
    for out, write in ((args.summary_csv, write_rows_csv), (args.summary_json, write_rows_json)):
        if out:
            write(Path(out), rows)
            print(f"  wrote {out}")
    return 1 if bad else 0
