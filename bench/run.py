"""Benchmarks of the navigation core. Prints figures; never asserts timings.

    python bench/run.py [--repeat 3] [--duration 60]

Throughput of IMU samples through strapdown mechanization alone, and through mechanization plus covariance
propagation (the navigator's IMU path), with a plain filterpy 21-state predict per sample as a baseline
measured in the same run. Each figure is the best of ``--repeat`` runs, in wall-clock time and in CPU time of
this (single-threaded) process; :func:`core` returns them as a dict (``bench/suite.py``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `companion` sets it (companion/cli.py), before numpy loads

from benchlib import bench_parser, machine_line, rates, timed


def core(repeat: int = 3, duration_s: float = 60.0) -> dict:
    """Strapdown only, navigator IMU path and filterpy's predict on the paper scenario's IMU samples."""
    import numpy as np
    from filterpy.kalman import KalmanFilter

    from companion.nav import kernel
    from companion.nav.config import FilterConfig
    from companion.nav.navigator import Navigator
    from companion.nav.strapdown import Strapdown
    from sitl.scenarios import make_scenario, simulate

    sim = simulate(make_scenario("paper", duration_s=duration_s), seed=0, camera=False)
    imu = sim.imu
    n = len(imu)
    t0 = sim.truth.nav_state(0.0)

    def mech(compiled: bool = True) -> None:
        ins = Strapdown(t0.copy(), compiled)
        for s in imu:
            ins.step(s)

    def nav_path_python() -> None:
        """The navigator with the Python step (what runs without numba)."""
        from companion.nav import strapdown

        step, strapdown.STEP = strapdown.STEP, strapdown.step_floats
        try:
            nav_path()
        finally:
            strapdown.STEP = step

    def nav_path() -> None:
        nav = Navigator(FilterConfig(), initial=t0.copy())
        for s in imu:
            nav.imu(s)

    def filterpy_predict() -> None:
        kf = KalmanFilter(dim_x=21, dim_z=2)
        F = np.eye(21) + 1e-3 * np.random.default_rng(0).normal(size=(21, 21))
        Q = np.eye(21) * 1e-6
        for _ in range(n):
            kf.predict(F=F, Q=Q)

    return {
        "samples": n,
        "repeat": repeat,
        "cov_interval_s": FilterConfig().cov_interval_s,
        "mechanization": rates(n, timed(mech, repeat)),
        "navigator_imu_path": rates(n, timed(nav_path, repeat)),
        "kernel": kernel.STATUS,
        "mechanization_python": rates(n, timed(lambda: mech(False), repeat)),
        "navigator_imu_path_python": rates(n, timed(nav_path_python, repeat)),
        "filterpy_predict": rates(n, timed(filterpy_predict, repeat)),
    }


def main() -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of the paper scenario (100 Hz IMU)")
    a = ap.parse_args()
    r = core(a.repeat, a.duration)
    m, nav, fp = r["mechanization"], r["navigator_imu_path"], r["filterpy_predict"]
    print(machine_line())
    print(f"IMU samples: {r['samples']} (paper scenario, 100 Hz, {a.duration:.0f} s), best of {a.repeat}")
    print("                                      samples/s (wall)   per CPU second")
    print(f"  strapdown mechanization only        {m['per_s']:10.0f}       {m['per_cpu_s']:10.0f}")
    print(f"  mechanization + covariance (nav)    {nav['per_s']:10.0f}       {nav['per_cpu_s']:10.0f}")
    mp, navp = r["mechanization_python"], r["navigator_imu_path_python"]
    print(f"  the same with the Python step (no compiled kernel; the kernel above: {r['kernel']})")
    print(f"  strapdown mechanization only        {mp['per_s']:10.0f}       {mp['per_cpu_s']:10.0f}"
          f"   (compiled / Python {m['per_cpu_s'] / mp['per_cpu_s']:.2f})")  # fmt: skip
    print(f"  mechanization + covariance (nav)    {navp['per_s']:10.0f}       {navp['per_cpu_s']:10.0f}"
          f"   (compiled / Python {nav['per_cpu_s'] / navp['per_cpu_s']:.2f})")  # fmt: skip
    print(f"  baseline: filterpy predict per step {fp['per_s']:10.0f}       {fp['per_cpu_s']:10.0f}")
    print(f"  ratio nav / filterpy-per-step       {nav['per_s'] / fp['per_s']:10.2f}       "
          f"{nav['per_cpu_s'] / fp['per_cpu_s']:10.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
