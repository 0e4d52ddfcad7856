"""Peer benchmark: our GPS/INS filter and pyins (PyPI python-ins) on the same real data, run time per IMU sample.

    python bench/peer.py [--duration 200] [--seed 0]

The data and both runners are the validation's (``companion/analysis/validation/rtk/``): the first DURATION seconds of
the car drive in ``../shared/data/rtk_drive`` (MEMS IMU at 100 Hz, RTK fixes degraded to a drone-class 1 Hz
receiver with 15 s outages every 60 s from 90 s), the same samples, fixes, initial state and settings for both, in
this process with OpenBLAS limited to one thread. Both filters start at our initialization (first fix faster
than 3 m/s, about 43 s into the drive); per sample is per IMU sample after that point. pyins' numba code is
compiled first on a 2-s run (about 10 s, not timed), after our filter has run once. Wall clock and CPU time (of
this process) are the runners' own, over the filter loop only.
:func:`bench` returns a dict (``bench/suite.py``).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `companion` sets it (companion/cli.py), before numpy loads

INIT_MARGIN_S = 2.0  # the compile run: this much of the drive after our filter's initialization


def data_available(data_dir: Path | None = None) -> bool:
    from companion.analysis.data import paths
    from companion.analysis.validation import rtk

    d = paths.dataset_dir(rtk.DATASET) if data_dir is None else data_dir
    return all((d / n).is_file() for n in ("imu_1934.csv", "gnss_1934_sf.pos"))


def bench(duration_s: float = 200.0, seed: int = 0, data_dir: Path | None = None) -> dict:
    """Ours and pyins on the first ``duration_s`` seconds of the drive: µs per IMU sample, wall and CPU."""
    from companion.analysis.data import paths, rtk_drive
    from companion.analysis.validation import rtk

    d = paths.dataset_dir(rtk.DATASET) if data_dir is None else data_dir
    imu = rtk_drive.load_imu(d / "imu_1934.csv")
    pos = rtk_drive.load_pos(d / "gnss_1934_sf.pos")
    inp = rtk.build_inputs(imu, pos, seed=seed, duration_s=duration_s)
    cfg = rtk.load_filter_config(rtk.DEFAULT_CONFIG, inp.lever_arm_b_m)
    with rtk.single_threaded_blas() as n_blas:
        # first calls (imports, pyins' numba compilation, pandas) on a short run from the same state, untimed
        t0 = time.perf_counter()
        _, init = rtk.run_ours(inp, cfg)
        warm = rtk.build_inputs(imu, pos, seed=seed, duration_s=init.nav.time_s + INIT_MARGIN_S)
        rtk.run_ours(warm, cfg)
        rtk.run_pyins(warm, cfg, init)
        warm_s = time.perf_counter() - t0
        ours, init = rtk.run_ours(inp, cfg)
        peer = rtk.run_pyins(inp, cfg, init)
    ours_cpu, peer_cpu = float(ours.info["cpu_time_s"]), float(peer.info["cpu_time_s"])
    n_ours = len(ours.t_s)  # samples from our initialization on (the run time also covers the ~43 s before it)
    n_peer = int(peer.info["increments"])
    return {
        "duration_s": float(inp.imu_t_s[-1]),
        "seed": seed,
        "filters_start_s": init.nav.time_s,
        "fixes": len(inp.fixes),
        "blas_libraries_limited_to_one_thread": n_blas,
        "warmup_s": warm_s,
        "ours": {
            "samples": n_ours,
            "samples_total": int(ours.info["imu_samples"]),
            "wall_s": ours.run_time_s,
            "cpu_s": ours_cpu,
            "us_per_sample": ours.run_time_s / n_ours * 1e6,
            "cpu_us_per_sample": ours_cpu / n_ours * 1e6,
        },
        "pyins": {
            "samples": n_peer,
            "wall_s": peer.run_time_s,
            "cpu_s": peer_cpu,
            "us_per_sample": peer.run_time_s / n_peer * 1e6,
            "cpu_us_per_sample": peer_cpu / n_peer * 1e6,
            "time_step_s": peer.info["time_step_s"],
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=200.0, help="seconds of the drive (> 50; whole drive: 549)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if not data_available():
        sys.exit("bench/peer.py: error: the rtk_drive dataset was not found (make data)")
    r = bench(a.duration, a.seed)
    o, p = r["ours"], r["pyins"]
    print(f"machine: {platform.machine()} python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}")
    print(f"car drive: {r['duration_s']:.0f} s, filters from {r['filters_start_s']:.1f} s, {r['fixes']} fixes; "
          f"warm-up {r['warmup_s']:.1f} s (not timed)")  # fmt: skip
    print("µs per IMU sample         wall clock   CPU")
    print(f"ours  ({o['samples']:6d} samples)  {o['us_per_sample']:9.1f}   {o['cpu_us_per_sample']:9.1f}")
    print(f"pyins ({p['samples']:6d} samples)  {p['us_per_sample']:9.1f}   {p['cpu_us_per_sample']:9.1f}")
    print(f"pyins / ours              {p['us_per_sample'] / o['us_per_sample']:9.1f}   "
          f"{p['cpu_us_per_sample'] / o['cpu_us_per_sample']:9.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
