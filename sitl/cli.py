"""`companion-sitl`: the mock autopilot. This version simulates a scenario's sensors offline and summarises
them; streaming them as MAVLink and scoring the companion's answers is the service issue's work."""

from __future__ import annotations

import argparse
import sys

import numpy as np

SCENARIOS = ("paper", "turn", "climb", "crosswind")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog="companion-sitl", description="Mock autopilot: simulated flights with sensor error models.")
    p.add_argument("--scenario", choices=SCENARIOS, default="paper", help="flight to simulate (default paper)")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's own)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        p.error("--duration must be positive")
    from .scenarios import make_scenario, simulate

    kw = {} if args.duration is None else {"duration_s": args.duration}
    sim = simulate(make_scenario(args.scenario, **kw), args.seed, camera=True)
    tr = sim.truth.state(np.array([0.0, sim.truth.traj.duration_s]))
    n_tracks = [len(f.ids) for f in sim.frames]
    print(f"scenario {args.scenario}, seed {args.seed}, {sim.truth.traj.duration_s:.1f} s")
    print(f"  start lat {np.degrees(tr.lat_rad[0]):.6f} lon {np.degrees(tr.lon_rad[0]):.6f} alt {tr.alt_m[0]:.1f} m")
    print(f"  end   lat {np.degrees(tr.lat_rad[1]):.6f} lon {np.degrees(tr.lon_rad[1]):.6f} alt {tr.alt_m[1]:.1f} m")
    print(f"  IMU samples {len(sim.imu)}, gyro bias {sim.imu_sim.gyro_bias_rps} rad/s")
    print(f"  GPS fixes {len(sim.gps)}, camera frames {len(sim.frames)}, tracks/frame {min(n_tracks)}–{max(n_tracks)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
