"""`companion-sitl`: the mock autopilot. Streams a simulated flight over MAVLink 2 like ArduPilot and scores the
companion's estimates against truth; ``--describe`` summarises a scenario's sensors offline instead."""

from __future__ import annotations

import argparse
import math
import os
import re
import sys

from companion.nav.imu_profiles import PROFILES

# Fixed-wing at 11 m/s, then the multirotor flights of sitl.trajectory.MULTIROTOR (docs/multirotor.md).
SCENARIOS = ("paper", "turn", "climb", "crosswind", "hover", "sideways", "yaw_spin", "survey", "battery_swap")
ZENOH_CONNECT, ZENOH_LISTEN = "tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"
CAMERA_RATE_HZ = (10.0, 30.0)  # allowed --camera-rate
_VEHICLE = re.compile(r"[A-Za-z0-9_-]+")  # one Zenoh key chunk, no wildcards or separators
_EPILOG = """\
faults (--fault KIND[:START[:DURATION]], repeatable; seconds of sim time; START defaults to 30, DURATION to
the kind's default in brackets):
  garbage [1]          random bytes every 0.2 s
  crc [1]              RAW_IMU frames with inverted CRC every 0.2 s
  absurd_imu           one IMU message of ±32000 at START
  duplicate [1]        IMU and GPS messages sent twice
  reorder [1]          IMU messages swapped in pairs
  gps_outage [60]      GPS_RAW_INT with fix_type 0 instead of the fixes (old name gps_nofix)
  gps_jump [3]         reported position 50 m off (multipath), bearing drawn from the seed, accuracies unchanged
  imu_gap [0.5]        no IMU messages (the next one covers only its own interval)
  imu_rate [10]        IMU stream at 20 Hz whatever was requested
  reboot [0]           autopilot reboot: boot time = sim − START from START on, sequence numbers restart, stream
                       rates back to their defaults, HEARTBEAT goes on; DURATION > 0: silent that long (booting)
                       (old name time_jump)
  link_drop [5]        the link is closed (nothing sent or received) and opened again after DURATION: udpout
                       from a new source port, udpin/tcpin listening again, tcp connecting again, serial reopened
  camera_blackout [10] black frames (--camera frames) or empty track messages (--camera tracks), on time
  zenoh_restart [5]    the camera's Zenoh session is closed and a new one opened after DURATION
The score (--score) has one entry per fault in fault_windows: recovered_after_s (from the fault's end until every
error stays inside recovery_bounds), the largest errors from the start to the recovery and the RMS after it; and
every STATUSTEXT the companion sent, stamped with sim time (statustext).
camera: each frame goes out right after the IMU message of its epoch, stamped with that autopilot boot time
(the RAW_IMU clock); Zenoh congestion control DROP, since a late frame is worth less than the next one.
exit status: 0 estimates came back, 1 none did, 2 bad arguments, link or Zenoh endpoint."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _fault(text: str) -> object:
    from .faults import Fault

    try:
        return Fault.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _parser() -> _Parser:
    p = _Parser(
        prog="companion-sitl",
        description="Mock autopilot: streams a simulated flight over MAVLink 2 and scores the companion's answers.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scenario", choices=SCENARIOS, default="paper", help="flight to simulate (default paper)")
    p.add_argument("--link", default="udpout:127.0.0.1:14550", help="pymavlink URL: udpout:, udpin:, tcp:, tcpin:, "
                   "or a serial device (default udpout:127.0.0.1:14550)")  # fmt: skip
    p.add_argument("--baud", type=int, default=921600, help="serial baud rate (default 921600)")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id of the vehicle, 1–255 (default 1)")
    p.add_argument("--speedup", type=float, default=1.0, help="sim seconds per wall second (default 1; 0 = unpaced)")
    p.add_argument("--duration", type=float, default=None, help="seconds of flight (default: the scenario's own)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--score", metavar="FILE", help="write the score as JSON")
    p.add_argument("--score-after", type=float, default=20.0, metavar="S", help="score sim time ≥ S (default 20)")
    p.add_argument("--trace", metavar="FILE", help="write every error against truth as CSV (quantity,t_s,error)")
    p.add_argument("--imu-msg", choices=("raw", "scaled", "highres"), default="raw",
                   help="RAW_IMU or SCALED_IMU (ArduPilot units) or HIGHRES_IMU (PX4, SI); default raw")  # fmt: skip
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                   help="autopilot type the HEARTBEAT announces (MAV_AUTOPILOT_ARDUPILOTMEGA or _PX4); the stream "
                   "is the same, --imu-msg picks its IMU message (PX4: highres); default ardupilot")  # fmt: skip
    p.add_argument("--imu-rate", type=float, default=100.0, metavar="HZ", help="simulated IMU rate (default 100)")
    p.add_argument("--imu-profile", choices=tuple(PROFILES), default=None, metavar="NAME",
                   help="fly this IMU profile (companion/nav/imu_profiles.py: "
                   f"{', '.join(PROFILES)}) instead of the paper's IMU")  # fmt: skip
    p.add_argument("--fault", type=_fault, action="append", metavar="KIND[:START[:DURATION]]", help="see below")
    p.add_argument("--describe", action="store_true", help="summarise the scenario's sensors offline and exit")
    c = p.add_argument_group("camera (Zenoh)")
    c.add_argument("--camera", choices=("off", "tracks", "frames"), default="off",
                   help="off (default; Zenoh is not opened), tracks (ideal feature tracks on companion/VEHICLE/camera/"
                   "tracks) or frames (rendered 640×480 mono8 images on sitl/VEHICLE/camera/image)")  # fmt: skip
    c.add_argument("--camera-rate", type=float, default=None, metavar="HZ",
                   help="frame rate, 10–30 Hz (default: the scenario camera's, 10)")  # fmt: skip
    c.add_argument("--vehicle", default="uav1", metavar="NAME", help="vehicle name in the Zenoh keys (default uav1)")
    c.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default {ZENOH_CONNECT}: the companion service)",
    )
    c.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default {ZENOH_LISTEN}: for a camera worker)",
    )
    return p


def _describe(args: argparse.Namespace) -> int:
    import numpy as np

    from .scenarios import make_scenario, simulate

    kw: dict = {} if args.duration is None else {"duration_s": args.duration}
    if args.imu_profile:
        kw |= {"imu": {"rate_hz": float(args.imu_rate)}, "imu_profile": args.imu_profile}
    sim = simulate(make_scenario(args.scenario, **kw), args.seed, camera=True)
    tr = sim.truth.state(np.array([0.0, sim.truth.traj.duration_s]))
    n_tracks = [len(f.ids) for f in sim.frames]
    print(f"scenario {args.scenario}, seed {args.seed}, {sim.truth.traj.duration_s:.1f} s")
    print(f"  start lat {np.degrees(tr.lat_rad[0]):.6f} lon {np.degrees(tr.lon_rad[0]):.6f} alt {tr.alt_m[0]:.1f} m")
    print(f"  end   lat {np.degrees(tr.lat_rad[1]):.6f} lon {np.degrees(tr.lon_rad[1]):.6f} alt {tr.alt_m[1]:.1f} m")
    print(f"  IMU samples {len(sim.imu)}, gyro bias {sim.imu_sim.gyro_bias_rps} rad/s")
    print(f"  GPS fixes {len(sim.gps)}, camera frames {len(sim.frames)}, tracks/frame {min(n_tracks)}–{max(n_tracks)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        p.error("--duration must be positive")
    if not (math.isfinite(args.speedup) and args.speedup >= 0):
        p.error("--speedup must be ≥ 0")
    if not (math.isfinite(args.imu_rate) and 0 < args.imu_rate <= 10000):
        p.error("--imu-rate must be in (0, 10000] Hz")
    if not math.isfinite(args.score_after):
        p.error("--score-after must be finite")
    if args.baud <= 0:
        p.error("--baud must be positive")
    if not 1 <= args.sysid <= 255:
        p.error("--sysid must be in 1..255")
    for opt in ("score", "trace"):
        path = getattr(args, opt)
        if path and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            p.error(f"--{opt}: no such directory for {path!r}")
    lo, hi = CAMERA_RATE_HZ
    if args.camera_rate is not None and not (math.isfinite(args.camera_rate) and lo <= args.camera_rate <= hi):
        p.error(f"--camera-rate must be in [{lo:g}, {hi:g}] Hz")
    if not _VEHICLE.fullmatch(args.vehicle):
        p.error(f"--vehicle {args.vehicle!r}: letters, digits, '_' and '-' only (it is part of a Zenoh key)")
    args.zenoh_connect = args.zenoh_connect or [ZENOH_CONNECT]
    args.zenoh_listen = args.zenoh_listen or [ZENOH_LISTEN]
    try:
        if args.describe:
            return _describe(args)
        from .autopilot_run import run

        return run(args)
    except KeyboardInterrupt:  # before the stream's own handlers are installed
        return 130


if __name__ == "__main__":
    sys.exit(main())
