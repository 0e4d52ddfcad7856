"""Our filter on the drive's inputs (:func:`run_ours`) and the track both filters are scored on."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.nav.config import FilterConfig
from companion.nav.types import NavState

from .inputs import Array, DriveInputs, imu_samples


# -- the two filters ----------------------------------------------------------------------------------------
@dataclass
class Track:
    """A filter's solution at the IMU rate (navigation point = IMU) and its 1σ at a lower rate."""

    name: str
    t_s: Array
    lat_rad: Array
    lon_rad: Array
    alt_m: Array
    vel_n_mps: Array  # (N, 3)
    C_b_n: Array  # (N, 3, 3)
    sd_t_s: Array
    sd_pos_n_m: Array  # (M, 3)
    sd_vel_n_mps: Array  # (M, 3)
    sd_yaw_rad: Array  # (M,)
    run_time_s: float
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class InitialState:
    """Where both filters start: our Navigator's initialization (first fix faster than 3 m/s)."""

    nav: NavState
    sd_pos_ne_m: float
    sd_pos_d_m: float
    sd_vel_mps: float
    sd_roll_pitch_rad: float
    sd_yaw_rad: float


def run_ours(inp: DriveInputs, cfg: FilterConfig, sd_every: int = 10) -> tuple[Track, InitialState]:
    """Our Navigator on the inputs: fixes handed over as the IMU passes their time (late by < 10 ms, which the
    navigator extrapolates). The wall time covers the navigator loop and the recording, not the input adapter;
    ``info["cpu_time_s"]`` is the CPU time of this process over the same loop."""
    from companion.nav import state as st
    from companion.nav.navigator import Navigator

    samples = imu_samples(inp)
    n = len(samples)
    t = np.full(n, np.nan)
    lat, lon, alt = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    vel, C = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    m = n // sd_every + 2
    sd_t, sd_yaw = np.full(m, np.nan), np.full(m, np.nan)
    sd_pos, sd_vel = np.full((m, 3), np.nan), np.full((m, 3), np.nan)
    nav = Navigator(cfg)
    fixes = inp.fixes
    j, k, ks = 0, 0, 0
    init: InitialState | None = None
    t_start, c_start = time.perf_counter(), time.process_time()
    for s in samples:
        while j < len(fixes) and fixes[j].time_s <= s.time_s:
            nav.gps(fixes[j])
            j += 1
        nav.imu(s)
        f = nav.filter
        if f is None:
            continue
        x = f.nav
        if init is None:
            P = f.P
            init = InitialState(
                x.copy(), math.sqrt(P[0, 0]), math.sqrt(P[2, 2]), math.sqrt(P[3, 3]),
                math.sqrt(P[6, 6]), math.sqrt(P[8, 8]),
            )  # fmt: skip
        t[k], lat[k], lon[k], alt[k] = x.time_s, x.lat_rad, x.lon_rad, x.alt_m
        vel[k] = x.vel_n_mps
        C[k] = x.C_b_n
        if k % sd_every == 0:
            e = nav.estimate()
            if e is not None:
                sd_t[ks], sd_pos[ks], sd_vel[ks], sd_yaw[ks] = e.time_s, e.sd_pos_n_m, e.sd_vel_n_mps, e.sd_euler_rad[2]
                ks += 1
        k += 1
    run_time, cpu_time = time.perf_counter() - t_start, time.process_time() - c_start
    if init is None:
        raise RuntimeError("our filter never initialized (no fix faster than filter.init.min_speed_mps)")
    counters = {key: v for key, v in sorted(nav.counters.items()) if not key.startswith("imu.received")}
    track = Track(
        "ours", t[:k], lat[:k], lon[:k], alt[:k], vel[:k], C[:k],
        sd_t[:ks], sd_pos[:ks], sd_vel[:ks], sd_yaw[:ks], run_time,
        {"counters": counters, "reset_counter": nav.reset_counter, "imu_samples": n, "n_error_states": st.N_CORE,
         "cpu_time_s": cpu_time},
    )  # fmt: skip
    return track, init
