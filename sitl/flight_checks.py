"""In-process flights of the navigator on a scenario, and the checks the multirotor requirements are stated in:
roll/pitch against truth, heading error after the first horizontal motion, the first fused vision pair.

The scenario's own faults (the battery swap's reboot) are applied as the autopilot applies them: nothing in the
silent window, boot time restarting at the reboot, so the navigator sees the time jump back and re-initializes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.nav.config import FilterConfig
from companion.nav.navigator import Navigator
from companion.nav.types import AidStatus, GpsFix, ImuSample, TrackFrame

from .scenarios import Scenario, SimRun, simulate
from .score import wrap_deg
from .trajectory import Truth

Arr = NDArray[np.float64]
Sample = ImuSample | GpsFix | TrackFrame


def reboots(scenario: Scenario) -> list[tuple[float, float]]:
    """(start, duration) [s] of the scenario's reboot faults (``reboot:START:DURATION``, as ``--fault`` takes)."""
    out = []
    for spec in scenario.faults:
        kind, *rest = spec.split(":")
        if kind in ("reboot", "time_jump"):
            nums = [float(x) for x in rest] + [30.0, 0.0][len(rest) :]
            out.append((nums[0], nums[1]))
    return out


def boot_time_events(
    sim: SimRun, reboot_windows: Sequence[tuple[float, float]] = ()
) -> list[tuple[float, int, Sample]]:
    """:meth:`SimRun.events` as the companion receives them: (sim time, kind, sample on the autopilot's clock).

    A reboot at S silent for D drops everything in [S, S + D); later samples are stamped t − S (boot time
    restarts at the reboot, as :class:`sitl.autopilot.MockAutopilot` does). One reboot at most."""
    if len(reboot_windows) > 1:
        raise ValueError("one reboot per flight at most")
    events = sim.events()
    if not reboot_windows:
        return events
    start, dur = reboot_windows[0]
    out = []
    for t, kind, x in events:
        if start <= t < start + dur:
            continue
        if t >= start:
            x = dataclasses.replace(x, time_s=x.time_s - start)  # type: ignore[arg-type]
        out.append((t, kind, x))
    return out


@dataclass
class NavRun:
    """The navigator's attitude at every IMU epoch where it had a solution (10 Hz), against truth (sim time)."""

    t_s: Arr  # sim time of each epoch
    euler_rad: Arr  # (N, 3) estimated roll, pitch, yaw
    truth_euler_rad: Arr  # (N, 3)
    navigator: Navigator
    statuses: list[tuple[float, AidStatus]]  # (sim time, status) of every aid record
    truth: Truth

    def roll_pitch_error_deg(self) -> Arr:
        """(N, 2) |roll|, |pitch| errors [deg]."""
        return np.abs(wrap_deg(np.degrees(self.euler_rad[:, :2] - self.truth_euler_rad[:, :2])))

    def heading_error_deg(self) -> Arr:
        """(N,) heading error [deg], wrapped to [−180, 180)."""
        return wrap_deg(np.degrees(self.euler_rad[:, 2] - self.truth_euler_rad[:, 2]))


def run_navigator(
    scenario: Scenario, seed: int, cfg: FilterConfig | None = None, camera: bool = True, every: int = 10
) -> NavRun:
    """Fly ``scenario`` (its faults applied, see :func:`boot_time_events`) through a :class:`Navigator`; the
    attitude is taken after every ``every``-th IMU sample."""
    sim = simulate(scenario, seed, camera=camera)
    nav = Navigator(cfg)
    rows: list[tuple[float, float, float, float]] = []
    statuses: list[tuple[float, AidStatus]] = []
    k = 0
    for t, kind, x in boot_time_events(sim, reboots(scenario)):
        if kind == SimRun.IMU:
            nav.imu(x)  # type: ignore[arg-type]
            k += 1
            att = nav.attitude()
            if att is not None and k % every == 0:
                rows.append((t, *att[0]))
        elif kind == SimRun.GPS:
            nav.gps(x)  # type: ignore[arg-type]
        else:
            nav.frame(x)  # type: ignore[arg-type]
        statuses += [(t, s) for s in nav.pop_statuses()]
    r = np.array(rows).reshape(-1, 4)
    truth_eul = sim.truth.state(r[:, 0]).euler_rad if len(r) else np.zeros((0, 3))
    return NavRun(r[:, 0], r[:, 1:], truth_eul, nav, statuses, sim.truth)


def first_motion_s(truth: Truth, speed_mps: float = 2.0, after_s: float = 0.0, step_s: float = 0.01) -> float | None:
    """The first sim time ≥ ``after_s`` at which the true horizontal speed exceeds ``speed_mps`` (None: never)."""
    t = np.arange(after_s, truth.traj.duration_s, step_s)
    v = truth.state(t).vel_n_mps
    fast = np.flatnonzero(np.hypot(v[:, 0], v[:, 1]) > speed_mps)
    return float(t[fast[0]]) if len(fast) else None


def heading_error_after_motion_deg(
    run: NavRun, settle_s: float = 15.0, speed_mps: float = 2.0, after_s: float = 0.0
) -> tuple[float | None, Arr]:
    """Heading error after the first horizontal motion above ``speed_mps``: (that time, |heading error| [deg] at
    every epoch from ``settle_s`` after it on). "Within 2° within 15 s of the first motion above 2 m/s" is
    ``max(errors) <= 2`` with the defaults. ``after_s``: look for the motion from then on (after a reboot)."""
    t0 = first_motion_s(run.truth, speed_mps, after_s)
    if t0 is None:
        return None, np.zeros(0)
    return t0, np.abs(run.heading_error_deg()[run.t_s >= t0 + settle_s])


def first_fused_vision_s(statuses: Iterable[tuple[float, AidStatus]], after_s: float = -math.inf) -> float | None:
    """Sim time of the first fused vision pair at or after ``after_s`` (None: none fused)."""
    return next((t for t, s in statuses if s.source == "vision" and s.fused and t >= after_s), None)
