"""Batch replay: `companion replay DIR` on an archive of logs, ``--jobs 2`` against the serial run, whole processes.

    python bench/batch.py [--logs 50] [--seconds 60] [--repeat 1]

The archive is ``--logs`` tlogs of a ``--seconds`` paper flight (RAW_IMU at 100 Hz, GPS), written once by the
simulator; each command is the whole `companion replay DIR --quiet` process (start-up, the Dask LocalCluster's
start for --jobs, every log), timed from outside, serial and parallel in turn (``--repeat`` pairs; the ratio is
taken pair by pair: the machine is shared and its speed drifts). Wall clock is the figure (the point of --jobs);
CPU seconds are of the command and its worker processes. Prints figures; asserts nothing about them.
:func:`bench` returns a dict (``bench/suite.py``).
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `companion` sets it (companion/cli.py), before numpy loads

from replay import write_tlog

ROOT = Path(__file__).resolve().parents[1]


def _command(archive: Path, jobs: int) -> list[str]:
    return [sys.executable, "-m", "companion.cli", "replay", str(archive), "--quiet", "--imu-profile", "paper-raw-imu",
            "--jobs", str(jobs)]  # fmt: skip


def _timed(cmd: list[str]) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    run = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {run.returncode}: {run.stderr[-500:]}")
    return {"wall_s": wall, "cpu_s": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)}


def bench(logs: int = 50, seconds: float = 60.0, repeat: int = 1, jobs: int = 2) -> dict:
    with tempfile.TemporaryDirectory() as d:
        archive = Path(d) / "archive"
        archive.mkdir()
        first = archive / "flight000.tlog"
        samples = write_tlog(first, seconds / 60.0)  # the paper flight stretched to ``seconds``
        for k in range(1, logs):
            shutil.copy(first, archive / f"flight{k:03d}.tlog")
        pairs = []
        for _ in range(max(1, repeat)):
            serial = _timed(_command(archive, 1))
            spread = _timed(_command(archive, jobs))
            pairs.append({"serial": serial, "jobs": spread, "ratio": spread["wall_s"] / serial["wall_s"]})
    best = min(pairs, key=lambda p: p["ratio"])
    ratios = sorted(p["ratio"] for p in pairs)
    return {"logs": logs, "seconds": seconds, "samples_per_log": samples, "jobs": jobs, "pairs": pairs,
            "median_ratio": ratios[len(ratios) // 2], "best": best}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds of flight per log (default 60)")
    ap.add_argument("--repeat", type=int, default=1, help="serial / --jobs pairs (default 1)")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    r = bench(a.logs, a.seconds, a.repeat, a.jobs)
    print(f"machine: {platform.machine()} python {platform.python_version()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    print(f"archive: {r['logs']} tlogs of {r['seconds']:.0f} s ({r['samples_per_log']} IMU samples each)")
    for k, p in enumerate(r["pairs"]):
        s, j = p["serial"], p["jobs"]
        print(f"pair {k}: serial {s['wall_s']:6.1f} s wall ({s['cpu_s']:6.1f} CPU s), --jobs {r['jobs']} "
              f"{j['wall_s']:6.1f} s wall ({j['cpu_s']:6.1f} CPU s): {p['ratio']:.2f}× the serial time")  # fmt: skip
    print(f"median ratio --jobs {r['jobs']} / serial: {r['median_ratio']:.2f} (target ≤ 0.6)")


if __name__ == "__main__":
    main()
