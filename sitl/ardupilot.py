"""ArduPilot SITL in the loop: start and stop ArduPlane/ArduCopter SITL processes on free loopback ports and fly
them with the companion (:func:`fly`, ``python -m sitl.ardupilot``).

The binaries come from ``../shared/ardupilot`` (or ``$ARDUPILOT_SITL_DIR``); :func:`find_binary` says why when they
are missing. Each SITL runs in its own scratch folder (it writes ``eeprom.bin``, ``logs/``, ``terrain/`` there) with
its parameter files given as ``--defaults``. Ports: instance ``-I N`` listens on TCP 5760/5762/5763 + 10·N (SERIAL0,
1, 2) and UDP 5501 + 10·N; :func:`free_instance` picks an N whose ports are all free. SERIAL0 is the ground station
(:mod:`sitl.ardupilot_link`), SERIAL1 the companion (``SERIAL1_PROTOCOL 2``), SERIAL2 the camera driver
(:mod:`sitl.ardupilot_camera`). Missions: :mod:`sitl.ardupilot_mission`; scoring: :mod:`sitl.ardupilot_score`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .ardupilot_link import COMPANION_COMPONENT, GroundStation, Recorder, mavutil
from .ardupilot_mission import CANBERRA, NAV_LAND, copter_mission, hand_takeoff, plane_mission
from .ardupilot_score import comparison_table, summarize
from .procs import free_port, process

MAV_STATE_BOOT = mavutil.mavlink.MAV_STATE_BOOT

VEHICLES = {"plane": ("arduplane", "plane", "plane.parm"), "copter": ("arducopter", "+", "copter.parm")}


class SitlUnavailableError(RuntimeError):
    """No ArduPilot SITL binary here; the message says where it was looked for."""


def sitl_dir() -> Path:
    env = os.environ.get("ARDUPILOT_SITL_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "ardupilot"


def find_binary(vehicle: str) -> Path:
    """The SITL executable of ``vehicle`` (plane, copter); raises :class:`SitlUnavailableError` saying why."""
    if vehicle not in VEHICLES:
        raise ValueError(f"vehicle {vehicle!r} is not one of {sorted(VEHICLES)}")
    exe = sitl_dir() / VEHICLES[vehicle][0]
    if not (exe.is_file() and os.access(exe, os.X_OK)):
        raise SitlUnavailableError(f"no ArduPilot SITL executable at {exe} (set ARDUPILOT_SITL_DIR)")
    return exe


def write_params(path: Path, params: Mapping[str, float]) -> Path:
    """A parameter file (``NAME VALUE`` per line) as ``--defaults`` reads it."""
    path.write_text("".join(f"{k} {v!r}\n" for k, v in params.items()))  # repr: :g would print 1835006 as 1.83501e+06
    return path


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_instance(first: int = 1, last: int = 200) -> int:
    """An instance number whose TCP serial ports and UDP RC port are all free for now."""
    for n in range(first, last):
        tcp = [5760 + 10 * n + k for k in (0, 2, 3)]
        if all(_port_free(p, socket.SOCK_STREAM) for p in tcp) and _port_free(5501 + 10 * n, socket.SOCK_DGRAM):
            return n
    raise RuntimeError(f"no free ArduPilot SITL instance in {first}..{last - 1}")


@dataclass
class Sitl:
    """A running SITL: its process, instance and the TCP ports of its serial ports."""

    proc: subprocess.Popen
    vehicle: str
    instance: int
    workdir: Path

    def port(self, serial: int) -> int:
        return 5760 + 10 * self.instance + (0, 2, 3)[serial]


@contextlib.contextmanager
def run_sitl(
    vehicle: str,
    workdir: Path,
    params: Mapping[str, float],
    speedup: float = 1.0,
    home: Sequence[float] = CANBERRA,
) -> Iterator[Sitl]:
    """Start the SITL of ``vehicle`` in ``workdir`` with its autotest defaults plus ``params``; stopped on exit."""
    exe = find_binary(vehicle)
    _, model, defaults = VEHICLES[vehicle]
    workdir.mkdir(parents=True, exist_ok=True)
    extra = write_params(workdir / "extra.parm", params)
    n = free_instance()
    args = [str(exe), "--model", model, "--speedup", f"{speedup:g}", f"-I{n}",
            "--home", ",".join(f"{x:.7f}" for x in home), "--defaults", f"{sitl_dir() / defaults},{extra}",
            "--sim-address=127.0.0.1", "--serial0", "tcp:0", "--serial1", "tcp:2", "--serial2", "tcp:3"]  # fmt: skip
    with process(args, workdir / "sitl.log", cwd=workdir) as p:
        s = Sitl(p, vehicle, n, workdir)
        _wait_listening(s, timeout_s=30.0)
        yield s


def _wait_listening(s: Sitl, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if s.proc.poll() is not None:
            raise RuntimeError(f"ArduPilot SITL exited ({s.proc.returncode}); see {s.workdir / 'sitl.log'}")
        if not _port_free(s.port(0), socket.SOCK_STREAM):
            return
        time.sleep(0.1)
    raise RuntimeError(f"ArduPilot SITL did not listen on {s.port(0)} within {timeout_s} s")


# ---- one flight ---------------------------------------------------------------------------------------------------

COMMON_PARAMS: dict[str, float] = {
    "SERIAL1_PROTOCOL": 2,  # the companion, MAVLink 2
    "SERIAL2_PROTOCOL": 2,  # the camera driver (truth for the camera model)
    # SITL paces every serial port at its baud rate (in sim time) and drops stream messages beyond it: at the
    # default 57600 the camera's 50 Hz ATTITUDE + SIM_STATE lost whole seconds, so all three run at 921600.
    "SERIAL0_BAUD": 921, "SERIAL1_BAUD": 921, "SERIAL2_BAUD": 921,
    "LOG_BACKEND_TYPE": 0,  # no DataFlash logs: disk and CPU on a shared machine
    "EK2_ENABLE": 0,  # plane.parm enables EKF2 next to EKF3; AHRS uses EKF3 (AHRS_EKF_TYPE 3)
}
VEHICLE_PARAMS: dict[str, dict[str, float]] = {
    "plane": {"SCHED_LOOP_RATE": 200},  # 50 Hz by default caps RAW_IMU below the 100 Hz the companion asks for
    "copter": {"AUTO_OPTIONS": 3, "WP_YAW_BEHAVIOR": 0},  # arm and take off in AUTO; the nose stays put (sideways legs)
}
# Configuration 3: no compass, EKF3 yaw from the companion's VISION_POSITION_ESTIMATE. Source set 1 (the flight):
# position and velocity from GPS, height from the barometer, yaw from ExternalNav, so EKF3 takes only the yaw of
# our message and never fuses our GPS-derived position a second time. Source set 2 (take-off, until the companion's
# yaw is usable): the same with EKF3's own GSF yaw; the ground station switches sets (MAV_CMD_SET_EKF_SOURCE_SET).
EXTNAV_PARAMS: dict[str, float] = {
    "COMPASS_USE": 0, "COMPASS_USE2": 0, "COMPASS_USE3": 0, "COMPASS_ENABLE": 0,
    "VISO_TYPE": 1,
    "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 3, "EK3_SRC1_POSZ": 1, "EK3_SRC1_VELZ": 3, "EK3_SRC1_YAW": 6,
    "EK3_SRC2_POSXY": 3, "EK3_SRC2_VELXY": 3, "EK3_SRC2_POSZ": 1, "EK3_SRC2_VELZ": 3, "EK3_SRC2_YAW": 8,
    # Every arming check but VISION (bit 18, "VisOdom: not healthy"): our estimate exists only once we move.
    "ARMING_CHECK": (1 << 21) - 2 - (1 << 18),
}  # fmt: skip
MAV_CMD_SET_EKF_SOURCE_SET = 42007
# ArduPilot stamps GPS_RAW_INT with the boot time its driver took the fix in (time_usec ≪ UNIX time, not the UNIX
# time MAVLink allows), and the SITL's receiver (SIM_GPS1_LAG_MS 100, 5 Hz) measured the position before that:
# matched along the SIMSTATE track (gps_stamp_lag_s), 918 fixes of a plane lap lie on the truth 83 ms before their
# stamp (78–85 ms), which is itself 81–121 ms before the fix reaches a link.
SITL_GPS_DELAY_S = 0.083


@dataclass
class FlightPlan:
    vehicle: str  # "plane" or "copter"
    extnav: bool = False  # configuration 3 (else 1 + 2: EKF3 with its compass, the companion listening)
    speedup: float = 4.0
    laps: int = 1  # plane: rectangles flown
    lap_m: tuple[float, float] = (1200.0, 500.0)  # plane: the rectangle, north × east
    box_m: float = 100.0  # copter: the square's side
    hover_s: tuple[float, float] = (15.0, 10.0)  # copter: the hovers before and after the square
    camera: bool = True
    restart_companion_at_s: float | None = None  # SIGKILL the companion at this boot time [s], start a new one
    max_wall_s: float = 600.0
    landing_speedup: float | None = None  # plane: the speed-up from the start of the landing (after the scored part)
    gps_delay_s: float = SITL_GPS_DELAY_S  # the companion's gps.delay_s
    heading: dict[str, bool] = field(default_factory=dict)  # the companion's [filter.heading], on top of the vehicle's
    params: dict[str, float] = field(default_factory=dict)  # more parameters, last word


def short_plan(vehicle: str, extnav: bool = False) -> FlightPlan:
    """The ``make test`` flight of ``vehicle``: the full flight's configuration on a smaller lap (900 m × 400 m) or
    box (50 m, straight from the take-off into the box, the last hover 8 s, the slow final descent from 3 m instead
    of 10 m), the plane's landing (after its scored window) at speed-up 12 and disarmed 2 s after touch-down. The
    flight itself stays at speed-up 4: above it the companion's vision falls behind on a loaded 2-core machine
    (most frames superseded, EKF3's yaw on ours 0.9–1.1° RMS at 6 and 8). The copter flies without the camera:
    its heading comes from the yaw estimator, and the one or two vision pairs fused on its box (sideways legs, the
    nose camera) sometimes pull its yaw and tilt off (docs/ardupilot.md); the full box flies with it."""
    if vehicle == "plane":
        return FlightPlan(vehicle, extnav, lap_m=(900.0, 400.0), landing_speedup=12.0,
                          params={"LAND_DISARMDELAY": 2})  # fmt: skip
    return FlightPlan(vehicle, extnav, box_m=50.0, hover_s=(0.0, 8.0), camera=False, params={"LAND_ALT_LOW": 300})


# A copter's companion: its course is not its heading (the README's multirotor set-up), and the heading comes from
# the yaw estimator, not from a vision pair: with the nose camera and the box's sideways and backward legs no pair
# is fused (translation off the optical axis) and the one alignment made early on the first leg came out 90–130°
# off with σ 10.6–11.6° (three flights), which GPS then took 10 s to pull in; with the estimator the heading is
# within 1° (docs/ardupilot.md).
MULTIROTOR_HEADING = {"from_course": False, "from_vision": False}


def companion_cmd(link_port: int, zenoh_port: int, workdir: Path, vehicle: str = "plane",
                  gps_delay_s: float = SITL_GPS_DELAY_S, heading: Mapping[str, bool] | None = None) -> list[str]:
    """``companion run`` on the SITL's SERIAL1, its state (persisted parameters, reset_counter) in ``workdir``,
    configured as the README says for the vehicle (a multirotor never takes its course for its heading) and for
    the receiver (``gps.delay_s``: the fix's age at its GPS_RAW_INT stamp); ``heading``: more of
    ``[filter.heading]``."""
    exe = Path(sys.executable).parent / "companion"
    base = [str(exe)] if exe.exists() else [sys.executable, "-m", "companion.cli"]
    conf = workdir / "companion.toml"
    # The receiver's latency is measured here (ardupilot_score.gps_stamp_lag_s, checked in the plane tests), so the
    # fix's time is known: no time σ (filter.gps.time_sd_s) as for a receiver whose latency is a guess.
    text = (f"state_directory = {json.dumps(str(workdir / 'state'))}\n\n[gps]\ndelay_s = {gps_delay_s!r}\n\n"
            "[filter.gps]\ntime_sd_s = 0.0\n")
    head = {**(MULTIROTOR_HEADING if vehicle == "copter" else {}), **(heading or {})}
    if head:
        text += "\n[filter.heading]\n" + "".join(f"{k} = {str(v).lower()}\n" for k, v in head.items())
    conf.write_text(text)
    return [*base, "run", "--config", str(conf), "--link", f"tcp:127.0.0.1:{link_port}", "--zenoh-listen",
            f"tcp/127.0.0.1:{zenoh_port}", "--no-record", "--health-file", str(workdir / "health.json")]  # fmt: skip


def camera_cmd(port: int, zenoh_port: int, home: Sequence[float]) -> list[str]:
    return [sys.executable, "-m", "sitl.ardupilot_camera", "--port", str(port), "--zenoh-connect",
            f"tcp/127.0.0.1:{zenoh_port}", "--home=" + ",".join(f"{x:.7f}" for x in home[:3])]  # fmt: skip


def fly(plan: FlightPlan, workdir: Path, home: Sequence[float] = CANBERRA,
        progress: Callable[[str], None] | None = None) -> Recorder:  # fmt: skip
    """Fly ``plan`` to the end of its mission (disarmed after landing) and return what the ground station heard."""
    say = progress or (lambda _s: None)
    params = {**COMMON_PARAMS, **VEHICLE_PARAMS[plan.vehicle], **(EXTNAV_PARAMS if plan.extnav else {}), **plan.params}
    if plan.vehicle == "plane":
        mission = plane_mission(home, laps=plan.laps, lap_m=plan.lap_m)
    else:
        mission = copter_mission(home, side_m=plan.box_m, hover_s=plan.hover_s)
    with contextlib.ExitStack() as stack:
        s = stack.enter_context(run_sitl(plan.vehicle, workdir / "sitl", params, plan.speedup, home))
        # The companion and the camera first: they take seconds of wall time to import and start, while the SITL
        # boots (GPS lock, EKF3 checks) in sim time.
        zport = free_port(socket.SOCK_STREAM)
        comp_cmd = companion_cmd(s.port(1), zport, workdir, plan.vehicle, plan.gps_delay_s, plan.heading)
        comp = stack.enter_context(process(comp_cmd, workdir / "companion.log"))
        others = [s.proc]
        if plan.camera:
            env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
            others.append(stack.enter_context(process(camera_cmd(s.port(2), zport, home), workdir / "camera.log",
                                                      env=env)))  # fmt: skip
        gcs = GroundStation(s.port(0))
        stack.callback(gcs.close)
        if plan.extnav:
            gcs.command(MAV_CMD_SET_EKF_SOURCE_SET, 2)
        gcs.upload_mission(mission)
        gcs.rec.mission_cmds = [int(it[0]) for it in mission]
        say("mission uploaded")
        rec = gcs.rec
        # The companion listens from before take-off: its HEARTBEAT says BOOT while its core loads.
        if not any(st != MAV_STATE_BOOT for _, st, _ in rec.companion_heartbeat):
            gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == COMPANION_COMPONENT
                         and m.system_status != MAV_STATE_BOOT, 90.0)  # fmt: skip
        say(f"companion heard at {rec.t_boot_s:.1f} s")
        if plan.vehicle == "copter" and plan.extnav:
            hand_takeoff(gcs, say)
        else:
            gcs.set_mode("AUTO")
            gcs.arm()
        say(f"armed at {rec.t_boot_s:.1f} s")
        if plan.vehicle == "plane":
            gcs.command(mavutil.mavlink.MAV_CMD_MISSION_START, 0, 0)
        switched = restarted = sped_up = landing = False
        land_seq = rec.mission_cmds.index(NAV_LAND)
        rc_before: int | None = None
        end = time.monotonic() + plan.max_wall_s
        while time.monotonic() < end:
            time.sleep(0.2)
            if plan.extnav and not switched and any(st == 4 for _, st, _ in rec.companion_heartbeat):
                gcs.command(MAV_CMD_SET_EKF_SOURCE_SET, 1)
                switched = True
                rec.statustext.append((rec.t_boot_s, "test: EKF source set 1 (yaw from ExternalNav)"))
            if not restarted and rec.t_boot_s >= (plan.restart_companion_at_s or math.inf):
                # A crash and a systemd-style restart: SIGKILL, then a new process at once. The new process takes
                # seconds of wall time to import and start, which the speed-up would multiply: real time until
                # its estimates are back.
                restarted = True
                gcs.set_param("SIM_SPEEDUP", 1)
                os.killpg(comp.pid, signal.SIGKILL)
                comp.wait()
                rec.restart_s = rec.t_boot_s
                rec.statustext.append((rec.t_boot_s, "test: companion killed and restarted"))
                log = workdir / "companion-restarted.log"
                comp = stack.enter_context(process(comp_cmd, log))
                rc_before = rec.vpe[-1][2] if rec.vpe else None
            if restarted and not sped_up and rec.vpe and rec.vpe[-1][2] != rc_before:
                sped_up = True
                gcs.set_param("SIM_SPEEDUP", plan.speedup)
            if plan.landing_speedup and not landing and rec.mission_seq and rec.mission_seq[-1][1] >= land_seq:
                landing = True  # the plane's scored window ends here (flight_window)
                gcs.set_param("SIM_SPEEDUP", plan.landing_speedup)
            if rec.modes and rec.modes[-1][2] is False and any(a for _, _, a in rec.modes):
                say(f"disarmed at {rec.t_boot_s:.1f} s")
                break
        else:
            raise TimeoutError(f"the mission did not end in {plan.max_wall_s} s (boot time {rec.t_boot_s:.1f} s)")
        gcs.close()  # before the SITL goes, or its reader would try to reconnect
        for p in (comp, *others):  # all at once: each takes seconds to stop, which the exit would add up
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        return rec


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m sitl.ardupilot", description="Fly ArduPilot SITL with the companion.")
    p.add_argument("--vehicle", choices=sorted(VEHICLES), default="plane")
    p.add_argument("--extnav", action="store_true", help="configuration 3: compass off, EKF3 yaw from the companion")
    p.add_argument("--compare", action="store_true",
                   help="fly configurations 1 + 2 and then 3 with --vehicle and print the comparison")  # fmt: skip
    p.add_argument("--laps", type=int, default=1)
    p.add_argument("--speedup", type=float, default=4.0)
    p.add_argument("--no-camera", action="store_true")
    p.add_argument("--short", action="store_true", help="the make-test flight (short_plan): smaller lap or box")
    p.add_argument("--restart-at", type=float, default=None, metavar="S", help="SIGKILL + restart the companion")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    rows = []
    for extnav in (False, True) if a.compare else (a.extnav,):
        plan = short_plan(a.vehicle, extnav) if a.short else FlightPlan(a.vehicle, extnav, laps=a.laps)
        plan = dataclasses.replace(plan, speedup=a.speedup, camera=not a.no_camera, restart_companion_at_s=a.restart_at)
        out = a.out / ("extnav" if extnav else "compass") if a.compare else a.out
        out.mkdir(parents=True, exist_ok=True)
        rec = fly(plan, out, progress=print)
        (out / "recorder.json").write_text(json.dumps(rec.to_json()))
        summary = summarize(rec, a.vehicle)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        print(json.dumps(summary, indent=1))
        if extnav:
            rows.append(("(3) EKF3, compass off, yaw from the companion", summary["autopilot"]))
        else:
            rows += [("(1) EKF3 with its compass", summary["autopilot"]), ("(2) companion", summary["companion"])]
    print(comparison_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
