"""Replay throughput: IMU samples per second end to end on a 10-minute 100 Hz tlog written by the simulator.

    python bench/replay.py [--minutes 10]

The tlog (8-byte timestamp + MAVLink 2 frame, as MAVProxy/QGroundControl write them) carries HEARTBEAT,
RAW_IMU and GPS_RAW_INT from the paper scenario; the figure is for `companion replay` minus process start-up,
with the navigator alone on the same samples as the baseline measured in the same run. Both wall-clock and
per-CPU-second rates are printed: on a shared machine the CPU time of the (single-threaded) replay is the
one-core figure.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `companion` sets it (companion/cli.py), before numpy loads

from benchlib import bench_parser, machine_line, rates, timed


def _simulation(minutes: float):
    from sitl.scenarios import make_scenario, simulate

    return simulate(make_scenario("paper", duration_s=minutes * 60.0), 0, camera=False)


def write_tlog(path: Path, minutes: float, sim=None, telemetry: bool = False) -> int:
    """A tlog of the paper scenario stretched to ``minutes`` (HEARTBEAT, RAW_IMU at 100 Hz, GPS_RAW_INT); returns
    the number of RAW_IMU messages. ``sim``: the simulation to write (made here otherwise). ``telemetry``: with
    what an autopilot streams to a ground station beside it, which the service only counts (VFR_HUD,
    GLOBAL_POSITION_INT, SERVO_OUTPUT_RAW and RC_CHANNELS at 10 Hz, SYS_STATUS at 2 Hz)."""
    from sitl import mavlink_io

    def beside(enc, n: int, t_us: int) -> list:
        if n % 10:
            return []
        ms = t_us // 1000
        out = [enc.vfr_hud_encode(11.0, 11.0, 90, 40, 50.0, 0.0),
               enc.global_position_int_encode(ms, 473977420, 85455940, 50000, 50000, 1100, 0, 0, 9000),
               enc.servo_output_raw_encode(t_us & 0xFFFFFFFF, 0, *[1500] * 8),
               enc.rc_channels_encode(ms, 8, *[1500] * 18, 255)]  # fmt: skip
        if n % 50 == 0:
            out.append(enc.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0))
        return out

    sim = sim if sim is not None else _simulation(minutes)
    return mavlink_io.write_tlog(path, sim, beside if telemetry else None)


def bench(minutes: float = 10.0, repeat: int = 3) -> dict:
    """``companion replay``'s Replayer on the tlog and the navigator alone on the same samples, wall clock and CPU
    time of this process, each the best of ``repeat`` runs (the machine is shared: the best run is the one least
    disturbed by other load)."""
    from companion.nav.navigator import Navigator
    from companion.onboard.config import load_config
    from companion.onboard.service import CompanionService  # imported by replay on first use: start-up
    from companion.record.replay import Replayer

    sim = _simulation(minutes)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "flight.tlog"
        n = write_tlog(path, minutes, sim)
        size = path.stat().st_size
        res = None

        def replay() -> None:
            nonlocal res
            res = Replayer(load_config(None), progress=False).run(path)

        t_replay = timed(replay, repeat)
    assert res is not None
    events = list(sim.events())

    # The same flight with an autopilot's telemetry beside it: frames the service only counts are CRC-checked and
    # counted, not decoded; the baseline decodes every frame (the replay before that), same run.
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "telemetry.tlog"
        write_tlog(path, minutes, sim, telemetry=True)
        tele_size = path.stat().st_size
        t_skip = timed(lambda: Replayer(load_config(None), progress=False).run(path), repeat)
        only_counts = CompanionService.only_counts
        CompanionService.only_counts = lambda self: False  # type: ignore[method-assign]
        try:
            t_all = timed(lambda: Replayer(load_config(None), progress=False).run(path), repeat)
        finally:
            CompanionService.only_counts = only_counts  # type: ignore[method-assign]

    def nav_only() -> None:
        nav = Navigator(load_config(None).filter)
        for _, kind, x in events:
            nav.imu(x) if kind == sim.IMU else nav.gps(x)

    return {
        "minutes": minutes,
        "samples": n,
        "tlog_bytes": size,
        "gps_fixes": res.service.nav.counters["gps.received"],
        "replay_imu_samples": res.imu_samples,
        "replay": rates(n, t_replay),
        "navigator": rates(n, timed(nav_only, repeat)),
        "telemetry_tlog_bytes": tele_size,
        "replay_telemetry": rates(n, t_skip),
        "replay_telemetry_decode_all": rates(n, t_all),
        "repeat": repeat,
    }


def main() -> None:
    ap = bench_parser(__doc__)
    ap.add_argument("--minutes", type=float, default=10.0)
    a = ap.parse_args()
    r = bench(a.minutes, a.repeat)
    rp, nv = r["replay"], r["navigator"]
    print(machine_line())
    print(f"tlog: {a.minutes:.0f} min, {r['samples']} RAW_IMU at 100 Hz, {r['gps_fixes']} GPS fixes")
    print(f"IMU samples per second, best of {r['repeat']}   wall clock   per CPU second (one core: the bar's measure)")
    print(f"companion replay (parse, adapters, service, filter): {rp['per_s']:9.0f}   {rp['per_cpu_s']:9.0f}")
    print(f"navigator alone on the same samples (baseline):      {nv['per_s']:9.0f}   {nv['per_cpu_s']:9.0f}"
          f"   (replay / baseline {rp['per_cpu_s'] / nv['per_cpu_s']:.2f})")  # fmt: skip
    sk, al = r["replay_telemetry"], r["replay_telemetry_decode_all"]
    print(f"with an autopilot's telemetry beside it ({r['telemetry_tlog_bytes'] / r['tlog_bytes']:.1f}× the bytes):")
    print(f"  companion replay (only-counted frames not decoded):  {sk['per_s']:9.0f}   {sk['per_cpu_s']:9.0f}")
    print(f"  every frame decoded (baseline, same run):           {al['per_s']:9.0f}   {al['per_cpu_s']:9.0f}"
          f"   (skipping / decoding {sk['per_cpu_s'] / al['per_cpu_s']:.2f})")  # fmt: skip


if __name__ == "__main__":
    main()
