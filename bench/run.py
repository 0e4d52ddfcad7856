"""Benchmarks of the navigation core. Prints figures; never asserts timings.

    python bench/run.py

Throughput of IMU samples through strapdown mechanization alone, and through mechanization plus covariance
propagation (the navigator's IMU path), with a plain filterpy 21-state predict per sample as a baseline
measured in the same run.
"""

from __future__ import annotations

import platform
import time

import numpy as np
from filterpy.kalman import KalmanFilter

from companion.nav.config import FilterConfig
from companion.nav.navigator import Navigator
from companion.nav.strapdown import Strapdown
from sitl.scenarios import make_scenario, simulate


def _rate(fn, n: int, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def main() -> None:
    sim = simulate(make_scenario("paper"), seed=0, camera=False)
    imu = sim.imu
    n = len(imu)
    t0 = sim.truth.nav_state(0.0)

    def mech() -> None:
        ins = Strapdown(t0.copy())
        for s in imu:
            ins.step(s)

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

    r_mech = _rate(mech, n)
    r_nav = _rate(nav_path, n)
    r_fp = _rate(filterpy_predict, n)
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}")
    print(f"IMU samples: {n} (paper scenario, 100 Hz, 60 s)")
    print(f"  strapdown mechanization only        {r_mech:10.0f} samples/s")
    print(f"  mechanization + covariance (nav)    {r_nav:10.0f} samples/s")
    print(f"  baseline: filterpy predict per step {r_fp:10.0f} samples/s")
    print(f"  ratio nav / filterpy-per-step       {r_nav / r_fp:10.2f}")


if __name__ == "__main__":
    main()
