"""A track against the withheld RTK fixes: outage-end position errors, velocity and heading statistics, NEES;
and the checks of the data's own conventions."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.analysis.data import rtk_drive
from companion.nav import earth
from companion.nav.metrics import anees_bounds, angle_diff, max_abs, rms

from .inputs import (
    HEADING_MAX_YAW_RATE_RPS,
    HEADING_MIN_SPEED_MPS,
    Array,
    DriveGeometry,
    DriveInputs,
    ned_from,
    rtk_velocity_lag_s,
)
from .run import Track


# -- evaluation ---------------------------------------------------------------------------------------------
@dataclass
class Errors:
    """A track against the reference at every reference epoch it covers (antenna point)."""

    t_s: Array
    pos_n_m: Array  # (N, 3) estimate − RTK
    vel_n_mps: Array
    sd_pos_n_m: Array
    sd_vel_n_mps: Array
    yaw_rad: Array
    sd_yaw_rad: Array
    cog_rad: Array  # RTK course over ground
    speed_mps: Array  # RTK horizontal speed
    yaw_rate_rps: Array  # from the gyros


def _interp_rows(t: Array, tp: Array, fp: Array) -> Array:
    flat = fp.reshape(len(tp), -1)
    out = np.column_stack([np.interp(t, tp, flat[:, i]) for i in range(flat.shape[1])])
    return out.reshape((len(t), *fp.shape[1:]))


def _sd_at(t: Array, sd_t: Array, sd: Array) -> Array:
    i = np.clip(np.searchsorted(sd_t, t, side="right") - 1, 0, len(sd_t) - 1)
    return sd[i]


def track_errors(track: Track, inp: DriveInputs) -> Errors:
    """Antenna position and velocity of the track (IMU point + C l, v + C(ω×l)) minus RTK, at reference epochs."""
    ref = inp.reference
    m = (ref.t_s >= track.t_s[0]) & (ref.t_s <= track.t_s[-1])
    t = ref.t_s[m]
    lat = np.interp(t, track.t_s, track.lat_rad)
    lon = np.interp(t, track.t_s, track.lon_rad)
    alt = np.interp(t, track.t_s, track.alt_m)
    vel = _interp_rows(t, track.t_s, track.vel_n_mps)
    C = _interp_rows(t, track.t_s, track.C_b_n)
    lever = np.asarray(inp.lever_arm_b_m, float)
    w_b = _interp_rows(t, inp.imu_t_s, inp.gyro_b_rps)
    lat_r, lon_r, h_r = ref.lat_rad[m], ref.lon_rad[m], ref.alt_m[m]
    R_M, R_N = earth.radii(float(np.mean(lat_r)))
    e_pos = np.column_stack(
        [(lat - lat_r) * (R_M + h_r), (lon - lon_r) * (R_N + h_r) * np.cos(lat_r), -(alt - h_r)]
    ) + np.einsum("nij,j->ni", C, lever)
    e_vel = vel + np.einsum("nij,nj->ni", C, np.cross(w_b, lever)) - ref.vel_n_mps[m]
    v_r = ref.vel_n_mps[m]
    yaw_rate = np.einsum("nj,nj->n", C[:, 2, :], w_b)  # body rate resolved on the local vertical
    return Errors(
        t, e_pos, e_vel,
        _sd_at(t, track.sd_t_s, track.sd_pos_n_m), _sd_at(t, track.sd_t_s, track.sd_vel_n_mps),
        np.arctan2(C[:, 1, 0], C[:, 0, 0]), _sd_at(t, track.sd_t_s, track.sd_yaw_rad),
        np.arctan2(v_r[:, 1], v_r[:, 0]), np.hypot(v_r[:, 0], v_r[:, 1]), yaw_rate,
    )  # fmt: skip


def evaluate(track: Track, inp: DriveInputs, t_start_s: float) -> dict[str, Any]:
    """The figures of one filter: outage-end position errors, velocity and heading statistics, NEES.

    NEES uses the diagonal σ (pyins reports no cross-covariances); the 95% bounds assume independent samples,
    which successive 4 Hz epochs are not, so for velocity and heading they are indicative only."""
    e = track_errors(track, inp)
    ends = []
    for o in inp.outages:
        i = int(np.searchsorted(e.t_s, o.end_s + 1e-6, side="right") - 1)
        if i < 0 or e.t_s[i] <= o.start_s:
            continue
        p, s = e.pos_n_m[i], e.sd_pos_n_m[i]
        ends.append(
            {
                "t_s": float(e.t_s[i]),
                "dead_reckoning_s": float(e.t_s[i] - o.start_s),
                "horizontal_err_m": float(math.hypot(p[0], p[1])),
                "vertical_err_m": float(abs(p[2])),
                "pos_err_n_m": p.round(3).tolist(),
                "sd_pos_n_m": s.round(3).tolist(),
                "nees_pos": float(np.sum((p / s) ** 2)),
                "heading_sd_deg": float(np.degrees(e.sd_yaw_rad[i])),
            }
        )
    h = np.array([x["horizontal_err_m"] for x in ends])
    v = np.array([x["vertical_err_m"] for x in ends])
    nees_pos = np.array([x["nees_pos"] for x in ends])

    w = e.t_s >= t_start_s
    ev, sv = e.vel_n_mps[w], e.sd_vel_n_mps[w]
    nees_vel = np.sum((ev / sv) ** 2, axis=1)
    in_outage = np.zeros(len(e.t_s), bool)
    for o in inp.outages:
        in_outage |= (e.t_s > o.start_s) & (e.t_s <= o.end_s)
    aided = w & ~in_outage

    hd = w & (e.speed_mps > HEADING_MIN_SPEED_MPS) & (np.abs(e.yaw_rate_rps) < HEADING_MAX_YAW_RATE_RPS)
    dpsi = angle_diff(e.yaw_rad[hd], e.cog_rad[hd])
    sd_psi = e.sd_yaw_rad[hd]
    return {
        "outage_end": {
            "count": len(ends),
            "horizontal_rms_m": rms(h),
            "horizontal_max_m": max_abs(h),
            "vertical_rms_m": rms(v),
            "vertical_max_m": max_abs(v),
            "anees_pos": float(np.mean(nees_pos)) if len(ends) else float("nan"),
            "anees_pos_95pct_bounds": anees_bounds(len(ends), 3),
            "per_outage": ends,
        },
        "aided": {
            "horizontal_pos_rms_m": rms(np.hypot(e.pos_n_m[aided, 0], e.pos_n_m[aided, 1])),
            "vertical_pos_rms_m": rms(e.pos_n_m[aided, 2]),
        },
        "velocity": {
            "epochs": int(w.sum()),
            "horizontal_rms_mps": rms(np.hypot(ev[:, 0], ev[:, 1])),
            "vertical_rms_mps": rms(ev[:, 2]),
            "rms_vel_n_mps": [rms(ev[:, i]) for i in range(3)],
            "horizontal_rms_in_outages_mps": rms(np.hypot(*e.vel_n_mps[w & in_outage, :2].T)),
            "horizontal_rms_with_gps_mps": rms(np.hypot(*e.vel_n_mps[aided, :2].T)),
            "anees_vel": float(np.mean(nees_vel)) if len(nees_vel) else float("nan"),
            "anees_vel_95pct_bounds_if_independent": anees_bounds(len(nees_vel), 3),
        },
        "heading": {
            "epochs": int(hd.sum()),
            "criteria": f"speed > {HEADING_MIN_SPEED_MPS} m/s, "
            f"|yaw rate| < {math.degrees(HEADING_MAX_YAW_RATE_RPS):.0f} deg/s",
            "minus_cog_mean_deg": float(np.degrees(np.mean(dpsi))) if len(dpsi) else float("nan"),
            "minus_cog_rms_deg": float(np.degrees(rms(dpsi))),
            "minus_cog_max_deg": float(np.degrees(max_abs(dpsi))),
            "sd_median_deg": float(np.degrees(np.median(sd_psi))) if len(sd_psi) else float("nan"),
            "nees_vs_cog": float(np.mean((dpsi / sd_psi) ** 2)) if len(dpsi) else float("nan"),
            "within_2sd_fraction": float(np.mean(np.abs(dpsi) < 2.0 * sd_psi)) if len(dpsi) else float("nan"),
        },
        "run_time_s": track.run_time_s,
        "info": track.info,
    }


def data_checks(imu: rtk_drive.ImuLog, pos: rtk_drive.PosLog, geometry: DriveGeometry) -> dict[str, float]:
    """What the data say about the documented conventions (independent of either filter)."""
    t = imu.t_gpst_s - imu.t_gpst_s[0]
    parked = t < 34.0
    f_b = geometry.C_imu_b @ imu.accel_mps2[parked].mean(axis=0)
    w_b = geometry.C_imu_b @ imu.gyro_rps[parked].mean(axis=0)
    ned = ned_from(pos.lat_rad, pos.lon_rad, pos.h_m, pos.lat_rad[0], pos.lon_rad[0], pos.h_m[0])
    tp = pos.t_gpst_s
    up_from_pos = -np.diff(ned[:, 2]) / np.diff(tp)
    up_reported = -0.5 * (pos.vel_ned_mps[1:, 2] + pos.vel_ned_mps[:-1, 2])  # both valid mid-interval ... roughly
    return {
        "parked_roll_deg": math.degrees(math.atan2(-f_b[1], -f_b[2])),
        "parked_pitch_deg": math.degrees(math.atan2(f_b[0], math.hypot(f_b[1], f_b[2]))),
        "parked_specific_force_mps2": float(np.linalg.norm(f_b)),
        "parked_gyro_b_dps": np.degrees(w_b).round(4).tolist(),
        "rtk_velocity_valid_before_stamp_s": rtk_velocity_lag_s(pos),
        "rtk_vertical_velocity_corr_with_dh_dt": float(np.corrcoef(up_from_pos, up_reported)[0, 1]),
    }
