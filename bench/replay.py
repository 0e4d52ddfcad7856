"""Replay throughput: IMU samples per second end to end on a 10-minute 100 Hz tlog written by the simulator.

    python bench/replay.py [--minutes 10]

The tlog (8-byte timestamp + MAVLink 2 frame, as MAVProxy/QGroundControl write them) carries HEARTBEAT,
RAW_IMU and GPS_RAW_INT from the paper scenario; the figure is for `companion replay` minus process start-up,
with the navigator alone on the same samples as the baseline measured in the same run. Both wall-clock and
per-CPU-second rates are printed: on a shared machine the CPU time of the (single-threaded) replay is the
one-core figure.
"""

from __future__ import annotations

import argparse
import os
import platform
import struct
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `companion` sets it (companion/cli.py), before numpy loads


def write_tlog(path: Path, minutes: float) -> int:
    from companion.adapters.mavlink_io import mavlink
    from sitl.mavlink_io import gps_raw_int, heartbeat, imu_message
    from sitl.scenarios import make_scenario, simulate

    sim = simulate(make_scenario("paper", duration_s=minutes * 60.0), 0, camera=False)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    n = 0
    with path.open("wb") as f:
        f.write(struct.pack(">Q", 0) + heartbeat(enc).pack(enc))
        for t, kind, x in sim.events():
            t_us = round(t * 1e6)
            if kind == sim.IMU:
                m = imu_message(enc, "raw", t_us, x.dvel_b_mps / x.dt_s, x.dtheta_b_rad / x.dt_s)
                n += 1
            else:
                m = gps_raw_int(enc, t_us, x)
            f.write(struct.pack(">Q", t_us) + m.pack(enc))
    return n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    a = ap.parse_args()
    from companion.config import load_config
    from companion.nav.navigator import Navigator
    from companion.replay import Replayer
    from companion.service import CompanionService  # noqa: F401  (imported by replay on first use: start-up)
    from sitl.scenarios import make_scenario, simulate

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "flight.tlog"
        n = write_tlog(path, a.minutes)
        c0, t0 = time.process_time(), time.perf_counter()
        res = Replayer(load_config(None), progress=False).run(path)
        t_replay, c_replay = time.perf_counter() - t0, time.process_time() - c0
    sim = simulate(make_scenario("paper", duration_s=a.minutes * 60.0), 0, camera=False)
    events = list(sim.events())
    nav = Navigator(load_config(None).filter)
    c0, t0 = time.process_time(), time.perf_counter()
    for _, kind, x in events:
        nav.imu(x) if kind == sim.IMU else nav.gps(x)
    t_nav, c_nav = time.perf_counter() - t0, time.process_time() - c0
    print(f"machine: {platform.machine()} python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}")
    print(f"tlog: {a.minutes:.0f} min, {n} RAW_IMU at 100 Hz, {res.service.nav.counters['gps.received']} GPS fixes")
    print("IMU samples per second            wall clock   per CPU second (one core: the bar's measure)")
    print(f"companion replay (parse, adapters, service, filter): {n / t_replay:9.0f}   {n / c_replay:9.0f}")
    print(f"navigator alone on the same samples (baseline):      {n / t_nav:9.0f}   {n / c_nav:9.0f}"
          f"   (replay / baseline {c_nav / c_replay:.2f})")  # fmt: skip


if __name__ == "__main__":
    main()
