"""`companion experiment paper`: section 5 of the paper, reproduced on our simulator and filter.

Writes ``metrics.json`` (summary and per-run figures), ``errors.csv`` (first run) and ``fig6.png`` (vision
off) or ``fig7.png`` (vision on). Run 0 is the paper's case: +10° error on each attitude axis and the paper's
fixed sensor biases; further runs (Monte Carlo) draw all initial errors from P0 and the biases from their σ.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.analysis import report
from companion.analysis.parallel import run_all
from companion.analysis.validation.error_grid import save_error_grid
from companion.nav import state as st
from companion.nav.config import FilterConfig, apply_imu_profile
from companion.nav.filter import initial_covariance
from companion.nav.metrics import anees_bounds, rms
from companion.nav.navigator import Navigator
from companion.nav.rotation import wrap_pi
from sitl.scenarios import make_scenario, simulate
from sitl.trajectory import Truth

Array = NDArray[np.float64]
OUTPUT_RATE_HZ = 10.0
# The experiment flies the sliding window (docs/vision_window.md: it meets the heading bars the single pair
# misses); `--vision-mode pair` reproduces the paper's method.
VISION_MODE = "window"
COLUMNS = [
    "t_s",
    "roll_err_deg",
    "pitch_err_deg",
    "yaw_err_deg",
    "vn_err_mps",
    "ve_err_mps",
    "vd_err_mps",
    "n_err_m",
    "e_err_m",
    "d_err_m",
]


@dataclass
class RunResult:
    t: Array
    err: Array  # (N, 9): roll, pitch, yaw [deg], vel NED [m/s], pos NED [m]
    sd: Array  # (N, 9): filter 1σ of the same
    nees_att: Array  # (N,) attitude NEES in the filter's own error definition
    statuses: dict[str, int]


def run_once(
    seed: int, vision: bool, paper_case: bool, cfg: FilterConfig | None = None, vision_mode: str | None = VISION_MODE
) -> RunResult:
    """One simulated flight of the paper scenario through the navigator; errors sampled at 10 Hz. ``vision_mode``
    ("window" or "pair", the paper's) replaces the configuration's (None: keep it)."""
    cfg = cfg or apply_imu_profile(FilterConfig(), "paper")  # the IMU the paper scenario flies
    cfg.vision.enabled = vision
    if vision_mode is not None:
        cfg.vision.mode = vision_mode
    overrides = {} if paper_case else {"imu": {"gyro_bias_rps": None, "accel_bias_mps2": None}}
    sim = simulate(make_scenario("paper", **overrides), seed, camera=vision)
    truth = sim.truth
    rng = np.random.default_rng(np.random.SeedSequence([seed, 101]))
    P0 = initial_covariance(cfg)
    dx0 = rng.multivariate_normal(np.zeros(st.N_CORE), P0)
    # The paper's initial attitude error is about 10° on each axis; Monte Carlo runs draw it from P0 (0.2 rad).
    if paper_case:
        dx0[st.ATT] = np.radians([10.0, 10.0, 10.0])
    # The filter starts with zero bias estimates, so its bias error is minus the true bias.
    dx0[st.BG] = -sim.imu_sim.gyro_bias_rps
    dx0[st.BA] = -sim.imu_sim.accel_bias_mps2
    t0 = truth.nav_state(0.0)
    t0.bias_gyro_rps = sim.imu_sim.gyro_bias_rps.copy()
    t0.bias_accel_mps2 = sim.imu_sim.accel_bias_mps2.copy()
    nav = Navigator(cfg, initial=st.perturb(t0, dx0), P0=P0)

    out_t: list[float] = []
    rec: dict[str, list] = {"err": [], "sd": [], "nees": []}
    period_us = round(1e6 / OUTPUT_RATE_HZ)
    _record(nav, truth, rec, 0.0)
    out_t.append(0.0)
    for _, kind, item in sim.events():
        if kind == 0:
            nav.imu(item)
            if round(item.time_s * 1e6) % period_us == 0:
                out_t.append(item.time_s)
                _record(nav, truth, rec, item.time_s)
        elif kind == 1:
            nav.gps(item)
        else:
            nav.frame(item)
    counts = {k: v for k, v in nav.counters.items() if k.startswith(("vision.", "gps_"))}
    return RunResult(np.array(out_t), np.array(rec["err"]), np.array(rec["sd"]), np.array(rec["nees"]), counts)


def _record(nav: Navigator, truth: Truth, recs: dict[str, list], t: float) -> None:
    est = nav.estimate()
    f = nav.filter
    assert est is not None and f is not None
    tr = truth.nav_state(t)
    s = truth.state([t])
    dx = st.error(f.nav, tr)
    eul_err = np.degrees(wrap_pi(est.euler_rad - s.euler_rad[0]))
    err = np.concatenate([eul_err, dx[st.VEL], dx[st.POS]])
    sd = np.concatenate([np.degrees(est.sd_euler_rad), est.sd_vel_n_mps, est.sd_pos_n_m])
    phi = dx[st.ATT]
    recs["err"].append(err)
    recs["sd"].append(sd)
    recs["nees"].append(float(phi @ np.linalg.solve(f.P[st.ATT, st.ATT], phi)))


def summarize(r: RunResult) -> dict[str, float]:
    t, e = r.t, r.err

    def at(ts: float) -> float:
        return float(abs(e[np.argmin(np.abs(t - ts)), 2]))

    w2060 = (t >= 20.0) & (t <= 60.0)
    w1060 = (t >= 10.0) & (t <= 60.0)
    return {
        "heading_err_deg_0s": at(0.0),
        "heading_err_deg_10s": at(10.0),
        "heading_err_deg_20s": at(20.0),
        "heading_err_deg_60s": at(60.0),
        "heading_rms_deg_20_60": rms(e[w2060, 2]),
        "roll_rms_deg_10_60": rms(e[w1060, 0]),
        "pitch_rms_deg_10_60": rms(e[w1060, 1]),
        "vel_rms_mps_10_60": rms(np.linalg.norm(e[w1060, 3:6], axis=1)),
        "pos_rms_m_10_60": rms(np.linalg.norm(e[w1060, 6:9], axis=1)),
        "heading_sd_deg_0s": float(r.sd[0, 2]),
        "heading_sd_deg_60s": float(r.sd[-1, 2]),
    }


def run_experiment(out: Path, vision: bool, seed: int, runs: int, progress: bool = True, jobs: int = 1,
                   cluster: str | None = None, vision_mode: str = VISION_MODE) -> dict:  # fmt: skip
    """The runs one after another here, or on ``jobs`` local processes or a Dask ``cluster``
    (:mod:`companion.analysis.parallel`): each run is seeded by its number alone, so the results are the same."""
    out.mkdir(parents=True, exist_ok=True)
    calls = [(seed + k, vision, k == 0, None, vision_mode) for k in range(runs)]
    results: list[RunResult] = [f.result() for f in run_all(run_once, calls, jobs, cluster,
                                                             "monte carlo" if progress else None)]  # fmt: skip
    per_run = [summarize(r) | {"seed": seed + k} for k, r in enumerate(results)]
    keys = [k for k in per_run[0] if k != "seed"]
    summary: dict[str, object] = {k: float(np.median([p[k] for p in per_run])) for k in keys}
    summary["runs"] = runs
    summary["vision"] = vision
    summary["vision_mode"] = vision_mode
    if runs > 1:
        t = results[0].t
        # Consistency after the convergence transient (the window of the heading bar): during the first 10–20 s
        # the heading is overconfident (the GPS-only phase with large tilt errors, see README), reported apart.
        win = (t >= 20.0) & (t <= 60.0)
        nees = np.mean([r.nees_att for r in results], axis=0)  # per-epoch ANEES over the runs
        lo, hi = anees_bounds(runs, 3)
        summary["anees_att"] = float(np.mean(nees[win]))
        summary["anees_att_window_s"] = [20.0, 60.0]
        summary["anees_att_bounds"] = [float(lo), float(hi)]
        summary["anees_att_frac_in_bounds"] = float(np.mean((nees[win] >= lo) & (nees[win] <= hi)))
        summary["anees_att_10_20"] = float(np.mean(nees[(t >= 10.0) & (t < 20.0)]))
    first = results[0]
    _write_csv(out / "errors.csv", first)
    fig = out / ("fig7.png" if vision else "fig6.png")
    plot_errors(first, fig, vision)
    metrics = {"summary": summary, "runs": per_run, "vision_status_first_run": first.statuses}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _write_csv(path: Path, r: RunResult) -> None:
    header = COLUMNS + ["sd_" + c for c in COLUMNS[1:]]
    rows = np.column_stack([r.t, r.err, r.sd])
    np.savetxt(path, rows, delimiter=",", header=",".join(header), comments="", fmt="%.6g")


def plot_errors(r: RunResult, path: Path, vision: bool) -> None:
    """The paper's Fig. 6/7 redrawn: position, velocity and attitude errors with 3σ envelopes."""
    groups = [
        ("position error [m]", [6, 7, 8], ["north", "east", "down"]),
        ("velocity error [m/s]", [3, 4, 5], ["north", "east", "down"]),
        ("attitude error [deg]", [0, 1, 2], ["roll", "pitch", "yaw"]),
    ]
    title = "Fig. 7 — vision-aided GPS/SINS" if vision else "Fig. 6 — GPS/SINS (no vision)"
    title += ": errors against truth, paper scenario (level, 50 m, 11 m/s)"
    save_error_grid(path, r.t, r.err, r.sd, groups, title)


def print_summary(m: dict) -> None:
    s = m["summary"]
    rows = [
        ("heading |err| at 10 s [deg]", "heading_err_deg_10s"),
        ("heading |err| at 20 s [deg]", "heading_err_deg_20s"),
        ("heading |err| at 60 s [deg]", "heading_err_deg_60s"),
        ("heading RMS 20–60 s [deg]", "heading_rms_deg_20_60"),
        ("roll RMS 10–60 s [deg]", "roll_rms_deg_10_60"),
        ("pitch RMS 10–60 s [deg]", "pitch_rms_deg_10_60"),
        ("velocity RMS 10–60 s [m/s]", "vel_rms_mps_10_60"),
        ("position RMS 10–60 s [m]", "pos_rms_m_10_60"),
    ]
    mode = f" ({s['vision_mode']})" if s["vision"] and "vision_mode" in s else ""
    print(f"paper scenario, vision {'on' if s['vision'] else 'off'}{mode}, runs {s['runs']}")
    for label, key in rows:
        print(f"  {label:<30} {s[key]:8.3f}")
    if "anees_att" in s:
        lo, hi = s["anees_att_bounds"]
        print(f"  {'attitude ANEES (20–60 s)':<30} {s['anees_att']:8.3f}   95% bounds [{lo:.3f}, {hi:.3f}]")
        print(f"  {'attitude ANEES (10–20 s)':<30} {s['anees_att_10_20']:8.3f}   (convergence transient)")


def write_report(out_dir: Path, m: dict, figures_dir: Path) -> Path:
    """`experiment paper --report DIR`: the metrics and the figure of the run as one self-contained page."""
    vision = bool(m["summary"]["vision"])
    return report.metrics_report(
        out_dir, "experiment_paper_" + ("vision" if vision else "no_vision"),
        f"companion experiment paper ({'GPS/INS with vision' if vision else 'GPS/INS only'})", m,
        sorted(figures_dir.glob("*.png")), facts=[("runs", m["summary"]["runs"]), ("vision", vision)],
    )  # fmt: skip
