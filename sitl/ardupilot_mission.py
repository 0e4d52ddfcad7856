"""Missions for ArduPilot SITL (pymavlink mission items) and how a copter without a compass is flown into one."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

from .ardupilot_link import GroundStation

CANBERRA = (-35.363261, 149.165230, 584.0, 353.0)  # ArduPilot's autotest home: lat, lon [deg], alt [m], heading
NAV_WAYPOINT, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF, DO_JUMP = 16, 19, 21, 22, 177


def offset(home: Sequence[float], north_m: float, east_m: float) -> tuple[float, float]:
    """(lat, lon) [deg] of a point north/east of home (flat Earth: missions span a few km)."""
    lat = home[0] + math.degrees(north_m / 6378137.0)
    return lat, home[1] + math.degrees(east_m / (6378137.0 * math.cos(math.radians(home[0]))))


def plane_mission(home: Sequence[float] = CANBERRA, alt_m: float = 60.0, laps: int = 2,
                  lap_m: tuple[float, float] = (1200.0, 500.0)) -> list[tuple]:  # fmt: skip
    """Take off north, fly ``laps`` of a ``lap_m`` (north × east) rectangle from 300 m south of home (long straight
    legs, four 90° turns), then land back on the runway from the south."""
    length, width = lap_m
    pts = [(length - 300.0, 0.0), (length - 300.0, width), (-300.0, width), (-300.0, 0.0)]
    items: list[tuple] = [(NAV_WAYPOINT, 0, 0, home[0], home[1], 0.0),
                          (NAV_TAKEOFF, 12, 0, *offset(home, 200, 0), alt_m)]  # fmt: skip
    first = len(items)
    items += [(NAV_WAYPOINT, 0, 0, *offset(home, n, e), alt_m) for n, e in pts]
    if laps > 1:
        items.append((DO_JUMP, first, laps - 1, 0.0, 0.0, 0.0))
    items.append((NAV_WAYPOINT, 0, 0, *offset(home, -500, 0), 30.0))
    items.append((NAV_LAND, 0, 0, *offset(home, 300, 0), 0.0))
    return items


def copter_mission(home: Sequence[float] = CANBERRA, alt_m: float = 20.0, side_m: float = 100.0,
                   hover_s: tuple[float, float] = (15.0, 10.0)) -> list[tuple]:  # fmt: skip
    """Take off to ``alt_m``, hover ``hover_s[0]``, fly a square (with WP_YAW_BEHAVIOR 0 the nose stays put, so two
    legs are sideways and one backwards), hover ``hover_s[1]`` and land."""
    items: list[tuple] = [(NAV_WAYPOINT, 0, 0, home[0], home[1], 0.0), (NAV_TAKEOFF, 0, 0, home[0], home[1], alt_m),
                          (NAV_LOITER_TIME, hover_s[0], 0, home[0], home[1], alt_m)]  # fmt: skip
    for n, e in [(side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)]:
        items.append((NAV_WAYPOINT, 0, 0, *offset(home, n, e), alt_m))
    items.append((NAV_LOITER_TIME, hover_s[1], 0, home[0], home[1], alt_m))
    items.append((NAV_LAND, 0, 0, home[0], home[1], 0.0))
    return items


EKF_POS_HORIZ_ABS = 16


def hand_takeoff(gcs: GroundStation, say: Callable[[str], None], alt_m: float = 15.0, timeout_s: float = 120.0) -> None:
    """A copter without a compass: EKF3 has no yaw on the ground, so no position and no AUTO. Arm in ALT_HOLD,
    climb on RC override, fly forward and back (the accelerations let EKF3's GSF find the yaw, and the companion
    its heading from the course) until EKF3 reports an absolute horizontal position, then hand over to AUTO."""
    rec = gcs.rec

    def rc(roll: int = 1500, pitch: int = 1500, throttle: int = 1500) -> None:
        gcs.conn.mav.rc_channels_override_send(*gcs.target, roll, pitch, throttle, 1500, 0, 0, 0, 0)

    gcs.set_mode("ALT_HOLD")
    gcs.arm()
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not (rec.relative_alt_m and rec.relative_alt_m[-1][1] >= alt_m):
        rc(throttle=1800)
        time.sleep(0.1)
    say(f"climbed to {alt_m} m at {rec.t_boot_s:.1f} s")
    t0 = rec.t_boot_s
    while time.monotonic() < end and not (rec.ekf_flags and rec.ekf_flags[-1][1] & EKF_POS_HORIZ_ABS):
        rc(pitch=1300 if int((rec.t_boot_s - t0) // 8.0) % 2 == 0 else 1700)  # 8 s forward, 8 s back (sim time)
        time.sleep(0.1)
    for _ in range(5):
        rc()
        time.sleep(0.1)
    if not (rec.ekf_flags and rec.ekf_flags[-1][1] & EKF_POS_HORIZ_ABS):
        raise TimeoutError(f"EKF3 had no horizontal position in {timeout_s} s of hand flying")
    gcs.set_mode("AUTO")
    gcs.conn.mav.rc_channels_override_send(*gcs.target, 0, 0, 0, 0, 0, 0, 0, 0)  # 0: back to the RC input
    say(f"EKF3 position at {rec.t_boot_s:.1f} s, AUTO")
