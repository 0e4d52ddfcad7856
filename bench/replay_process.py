"""Replay as a user runs it: the whole `companion replay FLIGHT.tlog --csv OUT` process on a 200 s flight at 400 Hz
IMU (80,000 samples), start-up included, beside pyins' filter alone on the same flight.

    python bench/replay_process.py [--seconds 200] [--rate 400] [--repeat 3] [--peer-seconds 200]

The flight is the paper scenario with its IMU at ``--rate`` (RAW_IMU) and GPS at 1 Hz, written as a tlog. Ours: the
command from exec to exit (interpreter, imports, the compiled kernel's cache, the replay, the CSV), timed from
outside, best of ``--repeat``. The peer: pyins' feedback filter (``run_feedback_filter``, its strapdown and EKF with
GNSS position and velocity, the validation's settings: companion/analysis/validation/rtk/peer.py) on the same IMU
samples and fixes from the truth's initial state, its own run time only (pandas set-up and numba compilation
excluded: a 5 s run first), on the first ``--peer-seconds`` of the flight. Both as IMU samples per second of wall
clock, in the same run. Prints figures; asserts nothing about them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `companion` sets it (companion/cli.py), before numpy loads

from replay import write_tlog

ROOT = Path(__file__).resolve().parents[1]
PROFILE = "paper-raw-imu"  # the filter's IMU: the simulator's


def simulate(seconds: float, rate_hz: float):
    from sitl.scenarios import make_scenario, simulate

    return simulate(make_scenario("paper", duration_s=seconds, imu={"rate_hz": rate_hz}), 0, camera=False)


def whole_process(tlog: Path, csv: Path, repeat: int) -> dict[str, float]:
    """Best wall clock and CPU seconds of ``repeat`` runs of the command."""
    cmd = [sys.executable, "-m", "companion.cli", "replay", str(tlog), "--quiet", "--imu-profile", PROFILE,
           "--csv", str(csv)]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    wall = cpu = float("inf")
    for _ in range(max(1, repeat)):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, cwd=ROOT, check=True, capture_output=True)
        wall = min(wall, time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = min(cpu, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
    return {"wall_s": wall, "cpu_s": cpu}


def _peer_inputs(sim, seconds: float):
    """The flight's first ``seconds`` as the peer runner takes them (the validation's inputs, duck-typed)."""
    imu = [s for s in sim.imu if s.time_s <= seconds]
    # GPS_RAW_INT has no vertical velocity (NaN in our fix); pyins' velocity measurement needs all three
    fixes = [dataclasses.replace(f, vel_n_mps=np.nan_to_num(np.asarray(f.vel_n_mps, float)))
             for _, f in sim.gps if f.time_s <= seconds]  # fmt: skip
    return SimpleNamespace(
        imu_t_s=np.array([s.time_s for s in imu]),
        gyro_b_rps=np.array([s.dtheta_b_rad / s.dt_s for s in imu]),
        accel_b_mps2=np.array([s.dvel_b_mps / s.dt_s for s in imu]),
        fixes=fixes,
        degradation=SimpleNamespace(sigma_pos_ne_m=3.7, sigma_pos_d_m=1.0, sigma_vel_mps=0.1),  # the scenario's GPS
        lever_arm_b_m=np.zeros(3),
    )


def peer(sim, seconds: float) -> dict[str, float]:
    """pyins' filter alone on the first ``seconds`` of the flight: its run time and samples per second."""
    from companion.analysis.validation.rtk.peer import run_pyins
    from companion.analysis.validation.rtk.run import InitialState
    from companion.nav.config import FilterConfig, apply_imu_profile

    cfg = apply_imu_profile(FilterConfig(), "paper")
    init = InitialState(sim.truth.nav_state(0.0), 3.0, 3.0, 0.3, 0.2, 0.2)
    run_pyins(_peer_inputs(sim, 5.0), cfg, init)  # numba compilation, pandas: not timed
    tr = run_pyins(_peer_inputs(sim, seconds), cfg, init)
    samples = int(tr.info["increments"])
    return {"samples": samples, "wall_s": tr.run_time_s, "cpu_s": float(tr.info["cpu_time_s"]),
            "per_s": samples / tr.run_time_s}  # fmt: skip


def bench(seconds: float = 200.0, rate_hz: float = 400.0, repeat: int = 3, peer_seconds: float = 200.0) -> dict:
    sim = simulate(seconds, rate_hz)
    with tempfile.TemporaryDirectory() as d:
        tlog = Path(d) / "flight.tlog"
        n = write_tlog(tlog, seconds / 60.0, sim)
        ours = whole_process(tlog, Path(d) / "est.csv", repeat)
    p = peer(sim, min(peer_seconds, seconds))
    return {"seconds": seconds, "rate_hz": rate_hz, "samples": n, "repeat": repeat,
            "process": ours | {"per_s": n / ours["wall_s"], "per_cpu_s": n / ours["cpu_s"]}, "pyins": p,
            "ratio": (n / ours["wall_s"]) / p["per_s"]}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=200.0)
    ap.add_argument("--rate", type=float, default=400.0, help="IMU rate [Hz] (default 400)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many processes (default 3)")
    ap.add_argument("--peer-seconds", type=float, default=200.0, help="pyins on this much of the flight")
    a = ap.parse_args()
    r = bench(a.seconds, a.rate, a.repeat, a.peer_seconds)
    pr, p = r["process"], r["pyins"]
    print(f"machine: {platform.machine()} python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}")
    print(f"flight: {r['seconds']:.0f} s, RAW_IMU at {r['rate_hz']:.0f} Hz ({r['samples']} samples), GPS 1 Hz")
    print(f"companion replay --csv, whole process, best of {r['repeat']}: {pr['wall_s']:.2f} s wall, "
          f"{pr['cpu_s']:.2f} CPU s: {pr['per_s']:,.0f} samples/s (target ≥ 40,000), {pr['per_cpu_s']:,.0f} per CPU s")
    print(f"pyins' filter alone, {p['samples']} samples: {p['wall_s']:.2f} s wall, {p['cpu_s']:.2f} CPU s: "
          f"{p['per_s']:,.0f} samples/s")  # fmt: skip
    print(f"ours / pyins: {r['ratio']:.1f}× (target ≥ 50×)")


if __name__ == "__main__":
    main()
