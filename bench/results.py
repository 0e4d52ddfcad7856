"""Regenerates the measured tables of docs/results.md from runs: ``make results``.

Runs the two validations (``companion validate rtk``, ``companion validate euroc --runs 10``), the paper
experiment's Monte Carlo in both vision modes (``companion experiment paper --runs 50 --vision-mode window|pair``)
and the replay of the real ArduCopter log, then rewrites each table of docs/results.md that stands between the
markers ``<!-- results:NAME -->`` and ``<!-- /results:NAME -->`` (NAME: rtk, euroc, dataflash, vision_window).
The prose around them is written by hand and is not touched. ``--from DIR`` reuses the outputs of an earlier run
(DIR/rtk, DIR/euroc, DIR/mc_window, DIR/mc_pair); ``--tables`` rewrites only the named ones; ``--check`` writes
nothing and exits 1 when a table in the document differs from the runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DOC = ROOT / "docs" / "results.md"
DATAFLASH_LOG = ("mavlink", "arducopter_real_log171.bin")
DATAFLASH_COMPARE_S = (45.0, 238.0)  # from 45 s after the heading was known to the crash at 239 s
EUROC_NAMES = {
    "ours, vision": "ours, GPS + vision (single pair)",
    "ours, vision (window)": "ours, GPS + vision (window)",
    "ours, no vision": "ours, GPS only",
    "pyins (GPS position)": "pyins, GPS position",
    "pyins (GPS position + velocity)": "pyins, GPS position + velocity",
}


def _companion(*args: str) -> None:
    exe = Path(sys.executable).with_name("companion")
    cmd = [str(exe), *args] if exe.exists() else [sys.executable, "-m", "companion.cli", *args]
    subprocess.run(cmd, check=True, env=os.environ | {"PYTHONPATH": str(ROOT)})


def _seconds(t: float) -> str:
    return f"{t:.1f} s" if t < 10 else f"{t:.0f} s"


def _fig(x: float) -> str:
    """Three significant figures above 10, two decimals below (as the tables were written)."""
    return f"{x:.3g}" if abs(x) >= 10 else f"{x:.2f}"


def rtk_table(m: dict[str, Any]) -> str:
    r = m["results"]
    o = {k: r[k]["outage_end"] for k in ("ours", "pyins")}
    v = {k: r[k]["velocity"] for k in ("ours", "pyins")}
    h = {k: r[k]["heading"] for k in ("ours", "pyins")}
    lo, hi = o["ours"]["anees_pos_95pct_bounds"]
    ratio = r["pyins"]["run_time_s"] / r["ours"]["run_time_s"]

    def row(label: str, f) -> str:
        return f"| {label} | {f('ours')} | {f('pyins')} |"

    return "\n".join([
        f"| seed {m['seed']}, {o['ours']['count']} outages | ours | pyins |",
        "|---|---|---|",
        row("outage-end horizontal RMS / max",
            lambda k: f"{o[k]['horizontal_rms_m']:.2f} / {o[k]['horizontal_max_m']:.2f} m"),
        row("outage-end vertical RMS / max",
            lambda k: f"{o[k]['vertical_rms_m']:.2f} / {o[k]['vertical_max_m']:.2f} m"),
        row(f"outage-end position ANEES (3 dof; 95% bounds {lo:.2f}–{hi:.2f})", lambda k: f"{o[k]['anees_pos']:.2f}"),
        row(f"velocity RMS horizontal / vertical (all epochs after {m['statistics_from_s']:.0f} s)",
            lambda k: f"{v[k]['horizontal_rms_mps']:.2f} / {v[k]['vertical_rms_mps']:.3f} m/s"),
        row("velocity ANEES (3 dof)", lambda k: f"{v[k]['anees_vel']:.2f}"),
        row("heading − course over ground, mean / RMS (> 5 m/s, < 3°/s yaw rate)",
            lambda k: f"{h[k]['minus_cog_mean_deg']:.2f}° / {h[k]['minus_cog_rms_deg']:.2f}°".replace("-", "−")),
        row("heading σ median; NEES against the course over ground",
            lambda k: f"{h[k]['sd_median_deg']:.2f}°; {h[k]['nees_vs_cog']:.2f}"),
        row("filter run time (same process, one BLAS thread)",
            lambda k: _seconds(r[k]["run_time_s"]) + (f" ({ratio:.0f}× ours)" if k == "pyins" else "")),
    ])  # fmt: skip


def euroc_table(m: dict[str, Any]) -> str:
    lines = [
        "| run | heading RMS | roll RMS | pitch RMS | heading NEES mean (χ²₁ 95% = 3.84) | epochs ≤ 3.84 | run time |",
        "|---|---|---|---|---|---|---|",
    ]
    best = min(s["heading_rms_deg"] for s in m["runs"])
    for s in m["runs"]:
        hdg = f"{_fig(s['heading_rms_deg'])}°"
        if s["heading_rms_deg"] == best:
            hdg = f"**{hdg}**"
        t = s["runtime_s"]
        lines.append(
            f"| {EUROC_NAMES.get(s['name'], s['name'])} | {hdg} | {s['roll_rms_deg']:.2f}° | {s['pitch_rms_deg']:.2f}° "
            f"| {_fig(s['heading_nees_mean'])} | {s['heading_nees_frac_below_chi2_95']:.0%} | {_seconds(t)} |"
        )
    mcs = m.get("monte_carlo_by_mode") or {}
    if mcs:  # the Monte Carlo of each vision mode, as a second table
        lines += ["", "| Monte Carlo | heading RMS median | max | runs ≤ 1.5° | heading ANEES (95% bounds) |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for mode, mc in mcs.items():
            per_run = sorted(mc["heading_rms_deg_per_run"])
            n = len(per_run)
            median = (per_run[(n - 1) // 2] + per_run[n // 2]) / 2.0
            lo, hi = mc["heading_anees_bounds_95"]
            inside = "inside" if lo <= mc["heading_anees"] <= hi else "outside"
            label = "window" if mode == "window" else "single pair"
            lines.append(
                f"| {label}, {n} runs | {median:.2f}° | {per_run[-1]:.2f}° | {sum(x <= 1.5 for x in per_run)} of {n} "
                f"| {mc['heading_anees']:.2f} ({inside} [{lo:.2f}, {hi:.2f}]) |"
            )
    return "\n".join(lines)


DATAFLASH_PROFILES = (  # (profile, IMU instance: None = the log's three blended, the default; label)
    ("pixhawk", None, "`pixhawk` (the default)"),
    ("pixhawk", 0, "`pixhawk`, first IMU alone (`--imu-instance 0`)"),
    ("multirotor-vibration", None, "`multirotor-vibration` (`config/arducopter_log.toml`)"),
    ("paper-raw-imu", None, "`paper-raw-imu` (the default before profiles)"),
)


def dataflash_table(data: Path | None = None) -> str:
    """The real ArduCopter flight per IMU profile (and the first IMU alone): attitude vs ATT (and AHR2) over
    DATAFLASH_COMPARE_S, and the GPS fixes gated up to its end."""
    from companion.analysis.data import paths
    from companion.onboard.config import load_config
    from companion.record.replay import Replayer, reference_difference

    log = data / Path(*DATAFLASH_LOG) if data else paths.require(*DATAFLASH_LOG)
    until = DATAFLASH_COMPARE_S[1]
    rows = ["| IMU profile | roll RMS / max | pitch RMS / max | yaw RMS / max | gated position / velocity "
            "| vs AHR2 (DCM) roll / pitch / yaw RMS |", "|---|---|---|---|---|---|"]  # fmt: skip
    for name, instance, label in DATAFLASH_PROFILES:
        res = Replayer(load_config(None, imu_profile=name), progress=False, imu_instance=instance).run(log)
        att = reference_difference(res, "autopilot ATT", *DATAFLASH_COMPARE_S)
        ahr = reference_difference(res, "autopilot AHR2", *DATAFLASH_COMPARE_S)
        if att is None or ahr is None:
            raise SystemExit(f"results: the replay of {log} has no ATT/AHR2 to compare with")
        cells = " | ".join(f"{att[a + '_rms_deg']:.2f}° / {att[a + '_max_deg']:.1f}°" for a in ("roll", "pitch", "yaw"))
        gated = []
        for src in ("gps_pos", "gps_vel"):
            st = [x for x in res.statuses if x.source == src and x.time_s <= until]
            gated.append((sum(x.reason == "gated" for x in st), len(st)))
        (gp, _), (gv, nv) = gated
        share = f" ({gv / nv:.1%})" if gv and nv else ""
        dcm = " / ".join(f"{ahr[a + '_rms_deg']:.2f}°" for a in ("roll", "pitch", "yaw"))
        rows.append(f"| {label} | {cells} | {gp} / {gv} of {nv}{share} | {dcm} |")
    return "\n".join(rows)


def vision_window_table(window: dict[str, Any], pair: dict[str, Any]) -> str:
    """The paper scenario's Monte Carlo, the sliding window against the single pair (docs/vision_window.md)."""
    import numpy as np

    def heading(m: dict[str, Any]) -> Any:
        return np.array([r["heading_rms_deg_20_60"] for r in m["runs"]])

    def anees(m: dict[str, Any], key: str) -> str:
        s = m["summary"]
        lo, hi = s["anees_att_bounds"]
        v = s[key]
        return f"{v:.2f} ({'inside' if lo <= v <= hi else 'outside'})"

    w, p = heading(window), heading(pair)
    lo, hi = window["summary"]["anees_att_bounds"]
    rows = [
        "| paper scenario, 50 runs | window | pair (the paper's method) | bar |",
        "|---|---|---|---|",
        f"| heading RMS 20–60 s, median | {np.median(w):.3f}° | {np.median(p):.3f}° | ≤ 0.15° |",
        f"| heading RMS 20–60 s, 90th percentile | {np.percentile(w, 90):.3f}° | {np.percentile(p, 90):.3f}° "
        "| ≤ 0.3° |",
        f"| heading RMS 20–60 s, max | {w.max():.3f}° | {p.max():.3f}° | ≤ 0.4° |",
        f"| runs above 0.3° | {int((w > 0.3).sum())} | {int((p > 0.3).sum())} | |",
        f"| heading σ at 60 s, median | {window['summary']['heading_sd_deg_60s']:.3f}° | "
        f"{pair['summary']['heading_sd_deg_60s']:.3f}° | |",
        f"| attitude ANEES 20–60 s | {anees(window, 'anees_att')} | {anees(pair, 'anees_att')} | "
        f"[{lo:.2f}, {hi:.2f}] |",
        f"| attitude ANEES 10–20 s | {anees(window, 'anees_att_10_20')} | {anees(pair, 'anees_att_10_20')} | "
        f"[{lo:.2f}, {hi:.2f}] |",
        f"| vision fused, run 0 | {window['vision_status_first_run'].get('vision.fused', 0)} | "
        f"{pair['vision_status_first_run'].get('vision.fused', 0)} | |",
    ]
    return "\n".join(rows)


def replace_tables(doc: str, tables: dict[str, str]) -> str:
    """``doc`` with each marked table replaced; a marker pair missing from it is an error, not a silent skip."""
    for name, table in tables.items():
        pat = re.compile(rf"(<!-- results:{name} -->\n).*?(\n<!-- /results:{name} -->)", re.S)
        if not pat.search(doc):
            raise SystemExit(f"results: {DOC.name} has no <!-- results:{name} --> … <!-- /results:{name} --> block")
        doc = pat.sub(lambda mo, t=table: mo.group(1) + t + mo.group(2), doc)
    return doc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--out", type=Path, default=ROOT / "out" / "results", help="where the runs write (default out/results)"
    )
    p.add_argument("--from", dest="reuse", type=Path, help="reuse the validation outputs in this directory")
    p.add_argument("--data", type=Path, help="the real recordings' folder (default: `companion data where`)")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 when docs/results.md differs")
    names = ("rtk", "euroc", "dataflash", "vision_window")
    p.add_argument("--tables", nargs="+", choices=names, default=list(names), help="only these tables (default all)")
    args = p.parse_args(argv)
    base = args.reuse or args.out
    want = set(args.tables)
    if args.reuse is None:
        if "rtk" in want:
            extra = ["--data", str(args.data / "rtk_drive")] if args.data else []
            _companion("validate", "rtk", "--out", str(base / "rtk"), *extra)
        if "euroc" in want:
            extra = ["--data", str(args.data / "euroc_v1_01")] if args.data else []
            _companion("validate", "euroc", "--out", str(base / "euroc"), "--runs", "10", *extra)
        if "vision_window" in want:
            for mode in ("window", "pair"):
                out = str(base / f"mc_{mode}")
                _companion("experiment", "paper", "--runs", "50", "--vision-mode", mode, "--out", out)

    def metrics(name: str) -> dict[str, Any]:
        return json.loads((base / name / "metrics.json").read_text())

    build = {
        "rtk": lambda: rtk_table(metrics("rtk")),
        "euroc": lambda: euroc_table(metrics("euroc")),
        "dataflash": lambda: dataflash_table(args.data),
        "vision_window": lambda: vision_window_table(metrics("mc_window"), metrics("mc_pair")),
    }
    tables = {name: build[name]() for name in names if name in want}
    old = DOC.read_text()
    new = replace_tables(old, tables)
    if args.check:
        print("docs/results.md is up to date" if new == old else "docs/results.md differs from the runs")
        return 0 if new == old else 1
    DOC.write_text(new)
    print(f"wrote {len(tables)} tables into {DOC}: {', '.join(tables)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
