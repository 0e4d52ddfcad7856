"""The fault campaign: ``companion run`` (and a camera worker) against ``companion-sitl --fault ...`` on loopback,
one row per fault, printed as a Markdown table.

    python -m sitl.campaign --out out/faults            # the full campaign (≈ 10 min on a 2-core machine)
    python -m sitl.campaign --out out/faults --quick    # the reduced CI variant (20 s GPS outage)

Every run flies the paper scenario (straight and level, 11 m/s, the paper's sensors) with several faults that do
not interfere, spaced so that each has a recovery window before the next. Each process is started and stopped
here; ports are free loopback ports. For each fault the row says how the service flagged it (the first matching
STATUSTEXT, in sim seconds after the fault's start, and the counters of its health file), when the estimate was
back inside ``sitl.score.RECOVERY_BOUNDS`` after the fault ended, the largest errors from the start to that
recovery, and the RMS errors after it until the next fault. Figures are in simulated seconds; wall-clock
dependent ones (a TCP reconnection waits for the service's 1 s retry) scale with the speed-up and are said so.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import re
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sitl.procs import SERVICE_READY_LINE, free_port, process, pty_pair, wait_for_line

BIN = Path(sys.executable).parent

# The service's STATUSTEXT that flags each fault kind (regular expressions on the text after "companion: ").
DETECT = {
    "gps_outage": r"GPS lost",
    "gps_jump": r"GPS position rejected|GPS lost",
    "imu_gap": r"IMU gap",
    "imu_rate": r"IMU at [0-9.]+ Hz",
    "reboot": r"reset: IMU time jumped back",
    "duplicate": r"IMU: \d+ duplicate|GPS: \d+ duplicate",
    "reorder": r"IMU: \d+ out-of-order",
    "link_drop": r"IMU gap|no IMU|link lost|link up again",
    "camera_blackout": r"camera: too few tracks|vision lost",
    "zenoh_restart": r"camera tracks silent|camera tracks resumed|vision lost",
}
# The health counters shown per kind ("svc." the service's, "nav." the navigator's).
COUNTERS = {
    "gps_outage": ("svc.gps.no_3d_fix", "nav.gps.lost"),
    "gps_jump": ("nav.gps_pos.gated", "nav.gps_pos.fused_reset"),
    "imu_gap": ("nav.imu.gap",),
    "imu_rate": ("svc.imu.rate_low",),
    "reboot": ("nav.imu.time_backward", "nav.filter.reset"),
    "duplicate": ("nav.imu.duplicate", "nav.gps.duplicate"),
    "reorder": ("nav.imu.out_of_order",),
    "link_drop": ("nav.imu.gap", "svc.link.lost", "svc.link.reopened", "svc.imu.stalled"),
    "camera_blackout": ("svc.vision.blind", "nav.vision.too_few_tracks"),
    "zenoh_restart": ("svc.tracks.gap", "svc.tracks.silent"),
}


@dataclasses.dataclass(frozen=True)
class Run:
    """One flight: the service, optionally a camera worker (``camera="frames"``), and the simulator."""

    name: str
    faults: tuple[str, ...]
    duration_s: float
    link: str = "udp"  # udp (sitl udpout → service udpin), tcp (sitl tcpin ← service tcp), tcpin (sitl tcp →
    # service tcpin) or serial (a pty pair)
    camera: str = "tracks"  # off (service without Zenoh: GPS/INS only) | tracks (ideal) | frames (real tracker)
    speedup: float = 6.0
    seed: int = 3
    note: str = ""

    @property
    def vision(self) -> bool:
        return self.camera != "off"


# The CI variant: four flights, ≈ 1.5 min of wall time in all on a 2-core machine. Speed-ups are modest because a
# host-side lag of L s of wall time is L × speed-up s of sensor time in the detection bounds, and the CI machine runs
# the in-process tests beside them: at 6× a starved service flagged a duplicate 3.2 s late (bound 1.0 s), and the
# serial pty relay (a Python thread in the test process) lost outputs.
QUICK = (
    Run(
        "udp_vision",
        (
            "gps_jump:30.5",
            "imu_gap:40.3",
            "duplicate:48:2",
            "reorder:55:2",
            "camera_blackout:62",
            "zenoh_restart:85",
            "imu_rate:105",
            "gps_outage:125:20",
            "link_drop:160:3",
            "reboot:175",
        ),
        200.0,
        speedup=4.0,
        note="UDP, ideal tracks, 4×",
    ),
    Run("tcp", ("link_drop:25:3",), 45.0, link="tcp", camera="off", speedup=3.0, note="TCP, GPS/INS, 3×"),
    Run(
        "tcpin",
        ("link_drop:25:3",),
        35.0,
        link="tcpin",
        camera="off",
        speedup=3.0,
        note="TCP, service listening, GPS/INS, 3×",
    ),
    Run("serial", ("link_drop:25:3",), 35.0, link="serial", camera="off", speedup=3.0, note="serial pty, GPS/INS, 3×"),
)
# The full campaign adds the 60 s GPS outage with and without vision (seeds 3–7: the drift depends on the IMU noise
# drawn) and the rendered-frames loop through the real tracker.
OUTAGE_SEEDS = (3, 4, 5, 6, 7)
FULL = (
    *QUICK,
    *(
        Run(
            f"outage_vision_s{seed}",
            ("gps_outage:30:60",),
            130.0,
            seed=seed,
            note=f"60 s GPS outage, tracks, seed {seed}",
        )
        for seed in OUTAGE_SEEDS
    ),
    *(
        Run(
            f"outage_no_vision_s{seed}",
            ("gps_outage:30:60",),
            130.0,
            camera="off",
            seed=seed,
            note=f"60 s GPS outage, GPS/INS, seed {seed}",
        )
        for seed in OUTAGE_SEEDS
    ),
    Run(
        "outage_frames",
        ("gps_outage:30:60",),
        130.0,
        camera="frames",
        speedup=2.0,
        note="60 s GPS outage, rendered frames → OpenCV tracker",
    ),
    Run(
        "frames",
        ("camera_blackout:30", "zenoh_restart:55"),
        80.0,
        camera="frames",
        speedup=2.0,
        note="rendered frames → OpenCV tracker",
    ),
)


def fly(run: Run, out: Path) -> dict[str, Any]:
    """Fly ``run`` with every process started and stopped here; returns the score, the service's health, the
    processes' exit statuses and whether the service was still up when the flight ended."""
    out.mkdir(parents=True, exist_ok=True)
    score, health = out / "score.json", out / "health.json"
    for f in (score, health):
        f.unlink(missing_ok=True)
    zport, sport = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    comp = [str(BIN / "companion"), "run", "--health-file", str(health), "--record-dir", str(out / "rec"),
            "--imu-profile", "paper-raw-imu"]  # the paper scenario's IMU through RAW_IMU
    comp += ["--zenoh-listen", f"tcp/127.0.0.1:{zport}"] if run.vision else ["--no-zenoh"]
    sim = [str(BIN / "companion-sitl"), "--scenario", "paper", "--speedup", f"{run.speedup:g}", "--duration",
           f"{run.duration_s:g}", "--seed", str(run.seed), "--score", str(score), "--trace", str(out / "trace.csv"),
           "--camera", run.camera,
           "--zenoh-connect", f"tcp/127.0.0.1:{zport}", "--zenoh-listen", f"tcp/127.0.0.1:{sport}"]  # fmt: skip
    for f in run.faults:
        sim += ["--fault", f]
    cam = [str(BIN / "companion"), "camera", "--source", "sim", "--connect", f"tcp/127.0.0.1:{zport}",
           "--connect", f"tcp/127.0.0.1:{sport}"]  # fmt: skip
    with contextlib.ExitStack() as stack:
        if run.link == "serial":
            a, b = stack.enter_context(pty_pair())
            sim_link, comp_link = a, b
        elif run.link == "tcp":
            port = free_port(socket.SOCK_STREAM)
            sim_link, comp_link = f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}"
        elif run.link == "tcpin":
            port = free_port(socket.SOCK_STREAM)
            sim_link, comp_link = f"tcp:127.0.0.1:{port}", f"tcpin:127.0.0.1:{port}"
        else:
            port = free_port()
            sim_link, comp_link = f"udpout:127.0.0.1:{port}", f"udpin:127.0.0.1:{port}"
        comp += ["--link", comp_link]
        sim += ["--link", sim_link]
        listening_sim = run.link == "tcp"  # the listening side starts first
        p_first = stack.enter_context(process(sim if listening_sim else comp, out / "first.log"))
        if listening_sim:
            time.sleep(1.5)
        else:
            wait_for_line(out / "first.log", SERVICE_READY_LINE, p_first)
        p_second = stack.enter_context(process(comp if listening_sim else sim, out / "second.log"))
        p_sim, p_comp = (p_first, p_second) if listening_sim else (p_second, p_first)
        if run.camera == "frames":
            time.sleep(0.5)
            stack.enter_context(process(cam, out / "camera.log"))
        p_sim.wait(timeout=run.duration_s / max(run.speedup, 0.5) + 120)
        service_up = p_comp.poll() is None
        time.sleep(0.3)
    logs = {p.name: p.read_text(errors="replace") for p in out.glob("*.log")}
    return {
        "run": dataclasses.asdict(run),
        "score": json.loads(score.read_text()) if score.exists() else None,
        "health": json.loads(health.read_text()) if health.exists() else None,
        "sitl_rc": p_sim.returncode,
        "service_rc": p_comp.returncode,
        "service_up_at_end": service_up,
        "tracebacks": [name for name, text in logs.items() if "Traceback" in text],
    }


def aid_records(rec_dir: Path, reboots_s: Sequence[float] = ()) -> list[dict[str, Any]]:
    """Every aid-source status record of the service's MCAP recordings (``/aid/gps_pos``, ``/aid/gps_vel``,
    ``/aid/vision``) in recorded order, each with ``sim_s``: its sensor time on the simulator's clock (the
    autopilot's boot time restarts at each of ``reboots_s``, sim seconds, in order)."""
    from mcap.reader import make_reader

    out: list[dict[str, Any]] = []
    for fn in sorted(rec_dir.glob("*.mcap")):
        with fn.open("rb") as f:
            msgs = make_reader(f).iter_messages(topics=["/aid/gps_pos", "/aid/gps_vel", "/aid/vision"])
            out += [json.loads(m.data) for _, _, m in msgs]
    epoch, last = 0, -float("inf")
    offsets = [0.0, *reboots_s]
    for r in out:  # a boot time more than 1 s below the previous one: the next boot
        if r["time_s"] < last - 1.0 and epoch + 1 < len(offsets):
            epoch += 1
        last = r["time_s"]
        r["sim_s"] = r["time_s"] + offsets[epoch]
    return out


def in_window(records: Sequence[dict[str, Any]], source: str, start_s: float, end_s: float) -> list[dict[str, Any]]:
    """The records of ``source`` whose measurement time lies in [start, end) of sim time."""
    return [r for r in records if r["source"] == source and start_s <= r["sim_s"] < end_s]


def counter(health: dict[str, Any] | None, name: str) -> int:
    """A health counter by its short name: ``svc.X`` (service) or ``nav.X`` (navigator)."""
    if health is None:
        return 0
    part, key = name.split(".", 1)
    return int(health["service" if part == "svc" else "navigator"].get(key, 0))


def detection(score: dict[str, Any], kind: str, start_s: float) -> tuple[float, str] | None:
    """(sim seconds after ``start_s``, text) of the first STATUSTEXT at or after the start that flags ``kind``."""
    pat = re.compile(DETECT[kind])
    for st in score["statustext"]:
        if st["t_s"] >= start_s - 1e-6 and pat.search(st["text"]):
            return st["t_s"] - start_s, st["text"].removeprefix("companion: ")
    return None


def rows(result: dict[str, Any], rec_dir: Path | None = None) -> list[dict[str, Any]]:
    """One row per fault of a flown run (see :func:`fly`); with the run's recording directory, also the GPS
    position records (fused / gated) of each fault's own window."""
    run, s, h = result["run"], result["score"], result["health"]
    reboots = [e["t_s"] for e in s["fault_log"] if e["kind"] == "reboot"]
    aid = aid_records(rec_dir, reboots) if rec_dir is not None else []
    out = []
    for w, f in zip(s["fault_windows"], s["faults"], strict=True):
        kind = f["kind"]
        det = detection(s, kind, f["start_s"])
        gps = in_window(aid, "gps_pos", f["start_s"], f["start_s"] + f["duration_s"])
        out.append({
            "run": run["name"], "note": run["note"], "kind": kind, "start_s": f["start_s"],
            "duration_s": f["duration_s"], "injected": f["injected"], "vision": run["camera"] != "off",
            "detected_after_s": det[0] if det else None, "detected_by": det[1] if det else None,
            "counters": {c: counter(h, c) for c in COUNTERS.get(kind, ())},
            "recovered_after_s": w["recovered_after_s"], "during_max": w["during_max"], "after_rms": w["after_rms"],
            "pos_h_at_end_m": w["pos_h_at_end_m"], "estimate_gap_max_s": w["estimate_gap_max_s"],
            "service_up": result["service_up_at_end"] and result["service_rc"] == 0 and not result["tracebacks"],
            "gps_pos_in_window": {"records": len(gps), "fused": sum(r["fused"] for r in gps),
                                  "gated": sum(r["reason"] == "gated" for r in gps)},
        })  # fmt: skip
    return out


def _f(x: float | None, fmt: str = ".1f", unit: str = "") -> str:
    return "—" if x is None else f"{x:{fmt}}{unit}"


def _errors(e: dict[str, float | None], vision: bool) -> str:
    rp = max((v for v in (e.get("roll"), e.get("pitch")) if v is not None), default=None)
    yaw = f" yaw {_f(e.get('yaw'), '.2f', '°')}" if vision else ""
    return f"att {_f(rp, '.2f', '°')}{yaw}, pos {_f(e.get('pos_h'), '.1f', ' m')}, vel {_f(e.get('vel'), '.2f')}"


def markdown(all_rows: Sequence[dict[str, Any]]) -> str:
    """The results table: one line per fault."""
    lines = [
        "| fault | run | detected how (STATUSTEXT after [s]; counters) | recovered after [s] | max error during "
        "(roll/pitch, yaw, horizontal position, velocity m/s) | RMS error after | service up |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in all_rows:
        det = f"“{r['detected_by']}” +{r['detected_after_s']:.1f}" if r["detected_by"] else "no STATUSTEXT"
        cnt = ", ".join(f"{k.split('.', 1)[1]} {v}" for k, v in r["counters"].items() if v)
        g = r.get("gps_pos_in_window") or {}
        if r["kind"] == "gps_jump" and g.get("records"):
            cnt += f"; GPS fixes in the jump: {g['gated']} of {g['records']} gated, {g['fused']} fused"
        fault = f"{r['kind']} {r['duration_s']:g} s @ {r['start_s']:g}"
        lines.append(
            f"| {fault} | {r['note']} | {det}{'; ' + cnt if cnt else ''} | {_f(r['recovered_after_s'])} | "
            f"{_errors(r['during_max'], r['vision'])} | {_errors(r['after_rms'], r['vision'])} | "
            f"{'yes' if r['service_up'] else '**no**'} |"
        )
    return "\n".join(lines)


def drift_table(all_rows: Sequence[dict[str, Any]]) -> str:
    """The 60 s GPS outages: horizontal drift at the outage's end and max |yaw| during it, per seed and camera."""
    out = [r for r in all_rows if r["kind"] == "gps_outage" and r["duration_s"] >= 60.0]
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in out:
        groups.setdefault(r["note"].rsplit(", seed", 1)[0], []).append(r)
    lines = ["| 60 s GPS outage | seeds | drift at the end [m], per seed | median | max yaw error during, per seed |",
             "|---|---|---|---|---|"]  # fmt: skip
    for name, rs in groups.items():
        seeds = [r["run"].rsplit("_s", 1)[-1] if "_s" in r["run"] else "3" for r in rs]
        drift = [r["pos_h_at_end_m"] for r in rs if r["pos_h_at_end_m"] is not None]
        med = sorted(drift)[len(drift) // 2] if drift else None
        yaw = [r["during_max"].get("yaw") for r in rs]
        lines.append(f"| {name} | {', '.join(seeds)} | {', '.join(_f(d) for d in drift)} | {_f(med)} | "
                     f"{', '.join(_f(y, '.2f', '°') for y in yaw)} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/faults"), help="output directory (default out/faults)")
    p.add_argument("--quick", action="store_true", help="the reduced CI variant (20 s GPS outage, no frames)")
    p.add_argument("--only", action="append", metavar="RUN", help="fly only this run (repeatable)")
    args = p.parse_args(argv)
    runs = [r for r in (QUICK if args.quick else FULL) if not args.only or r.name in args.only]
    results, all_rows = [], []
    for run in runs:
        t0 = time.monotonic()
        res = fly(run, args.out / run.name)
        results.append(res)
        if res["score"] is None:
            print(f"{run.name}: no score (sitl exit {res['sitl_rc']}); see {args.out / run.name}", file=sys.stderr)
            continue
        all_rows += rows(res, args.out / run.name / "rec")
        print(f"{run.name}: {time.monotonic() - t0:.0f} s wall", file=sys.stderr, flush=True)
    (args.out / "results.json").write_text(json.dumps({"results": results, "rows": all_rows}, indent=2))
    table = markdown(all_rows)
    if any(r["kind"] == "gps_outage" and r["duration_s"] >= 60.0 for r in all_rows):
        table += "\n\n" + drift_table(all_rows)
    (args.out / "results.md").write_text(table + "\n")
    print(table)
    return 0 if all(r["service_up"] for r in all_rows) and len(all_rows) else 1


if __name__ == "__main__":
    sys.exit(main())
