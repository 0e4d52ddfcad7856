"""The benchmark suite: every figure of the product in one run, printed as one Markdown table.

    python bench/suite.py [--quick] [--json OUT] [--set NAME=VALUE]...

Rows (each with the baseline or peer measured in the same run where there is one):
  1. ingest + filter IMU samples/s in process, against the navigator alone (bench/service.py), and the
     navigator's IMU path against a plain filterpy 21-state predict per sample (bench/run.py);
  2. replay samples/s on a 10-minute 100 Hz simulator tlog, wall clock and per CPU second (bench/replay.py);
  3. RAW_IMU → ATTITUDE latency median / p99 over loopback UDP at 100 Hz and 400 Hz IMU, real time
     (bench/service.py);
  4. camera worker frames/s at 640×480, wall clock and per CPU second, against OpenCV's pyramidal LK alone
     (bench/camera.py);
  5. CPU % of one core and RSS of `companion run` at 100 Hz IMU + 20 Hz feature tracks, real time
     (bench/service.py);
  6. GPS/INS run time per IMU sample, ours against pyins on the real car drive (bench/peer.py);
  7. frame time → vision fusion latency in `companion run`, median / p99, live on loopback: rendered frames through
     the real tracker (`companion camera`), and ideal tracks (bench/vision_latency.py).
  8. the whole `companion replay FLIGHT.tlog --csv` process on a 200 s flight at 400 Hz IMU, start-up included,
     against pyins' filter alone on the same flight (bench/replay_process.py);
  9. `companion replay DIR` on an archive of 50 logs, --jobs 2 against serial, whole processes (bench/batch.py);
 10. start-up: `companion run` from exec to its first HEARTBEAT and to its loop, the replay path's import, and
     `companion replay` from exec to its loop, against `python -c pass` (bench/startup.py).
In-process figures (1, 2, 6) are per CPU second of this process where said: the machine is shared and wall-clock
figures move with its load; OpenBLAS runs one thread, as `companion` sets it. The full run takes about 7 minutes
(2 of them row 7's two real-time flights) before rows 8–10, which add several minutes (pyins' filter on 80,000
samples, two batches of 50 logs), ``--quick`` about two (small sizes: a smoke run, not figures
to quote). ``--set NAME=VALUE`` overrides one size (the names are those of :class:`Sizes`). Prints figures; never
asserts timings. Progress goes to stderr, the header line and the table to stdout; ``--json OUT`` writes every
figure.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as `companion` sets it (companion/cli.py), before numpy loads


@dataclass
class Sizes:
    repeat: int = 3  # rows 1: best of this many
    core_s: float = 60.0  # rows 1: seconds of the paper scenario (100 Hz IMU)
    replay_min: float = 10.0  # row 2: minutes of tlog
    latency_s: float = 20.0  # row 3: seconds of flight per IMU rate
    latency_after_s: float = 5.0  # row 3: latencies from this sim time on
    camera_frames: int = 300  # row 4
    camera_repeat: int = 3  # row 4: best of this many
    resources_s: float = 60.0  # row 5: sampling window
    resources_warmup_s: float = 10.0  # row 5: from the simulator's start to the window
    peer_s: float = 200.0  # row 6: seconds of the car drive (the filters start at 43 s)
    vision_s: float = 60.0  # row 7: seconds of the paper flight per loop
    vision_speedup: float = 1.0  # row 7: simulator speed-up (real time)
    process_s: float = 200.0  # row 8: seconds of flight replayed by the whole `companion replay --csv` process
    process_rate_hz: float = 400.0  # row 8: its IMU rate
    process_repeat: int = 3  # row 8: best of this many processes
    process_peer_s: float = 200.0  # row 8: seconds of the same flight through pyins' filter
    batch_logs: int = 50  # row 9: logs in the archive
    batch_s: float = 60.0  # row 9: seconds of flight per log
    batch_repeat: int = 1  # row 9: serial / --jobs 2 pairs
    startup_repeat: int = 5  # row 10: best of this many fresh interpreters


QUICK = Sizes(repeat=1, core_s=30.0, replay_min=1.0, latency_s=8.0, latency_after_s=3.0, camera_frames=60,
              camera_repeat=1, resources_s=10.0, resources_warmup_s=6.0, peer_s=60.0, vision_s=16.0,
              vision_speedup=2.0, process_s=20.0, process_repeat=1, process_peer_s=10.0, batch_logs=6, batch_s=20.0,
              startup_repeat=1)  # fmt: skip


# -- the machine ------------------------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def openblas_threads() -> int | None:
    """Threads of the OpenBLAS loaded by numpy (None if not found): ``openblas_get_num_threads`` of the library
    in /proc/self/maps."""
    import numpy  # noqa: F401  (loads its OpenBLAS)

    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and ".so" in line})
    except OSError:
        return None
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_", "openblas_get_num_threads"):
            if hasattr(lib, name):
                return int(getattr(lib, name)())
    return None


def machine() -> dict[str, Any]:
    import cv2
    import numpy

    blas: dict[str, Any] = {}
    with contextlib.suppress(Exception):  # the layout of numpy's build information is not a stable interface
        blas = numpy.show_config(mode="dicts")["Build Dependencies"]["blas"]
    return {
        "machine": platform.machine(),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "system": f"{platform.system()} {platform.release()}",
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "numpy": numpy.__version__,
        "blas": blas.get("openblas configuration") or blas.get("name") or "unknown",
        "blas_threads": openblas_threads(),
        "openblas_num_threads_env": os.environ.get("OPENBLAS_NUM_THREADS"),
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def header(m: dict[str, Any], load0: tuple[float, ...], load1: tuple[float, ...], quick: bool, wall_s: float) -> str:
    def la(x: tuple[float, ...]) -> str:
        return "/".join(f"{v:.1f}" for v in x)

    return (
        f"Machine: {m['machine']}, {m['cpu']}, {m['cores']} cores ({m['cores_usable']} usable), {m['system']}; "
        f"{m['python']}; numpy {m['numpy']} ({m['blas']}; BLAS threads {m['blas_threads']}, "
        f"OPENBLAS_NUM_THREADS={m['openblas_num_threads_env']}); OpenCV {m['opencv']} ({m['opencv_threads']} threads). "
        f"Load average (1/5/15 min) {la(load0)} at the start, {la(load1)} at the end: a shared, noisy machine, "
        f"so wall-clock figures move with the other work on it; CPU-time figures move less, but they move too. "
        f"{m['utc']}, "
        f"{'--quick (smoke sizes, not figures to quote), ' if quick else ''}suite {wall_s:.0f} s."
    )


# -- rows -------------------------------------------------------------------------------------------------------
def row(id_: str, what: str, figure: float | list[float] | None, unit: str, baseline: str | None = None,
        baseline_figure: float | None = None, notes: str = "", ratio_note: str = "") -> dict[str, Any]:  # fmt: skip
    ratio = None
    if baseline_figure is not None and figure is not None and not isinstance(figure, list):
        ratio = figure / baseline_figure
    return {"id": id_, "measurement": what, "figure": figure, "unit": unit, "baseline": baseline,
            "baseline_figure": baseline_figure, "ratio": ratio, "ratio_note": ratio_note, "notes": notes}  # fmt: skip


def _n(x: float | None, digits: int = 3) -> str:
    """A figure with ``digits`` significant digits and thousands separators; integers above 1000."""
    if x is None or not math.isfinite(x):
        return "—"
    if abs(x) >= 1000:
        return f"{round(x, -math.floor(math.log10(abs(x))) + digits - 1):,.0f}"
    if x == 0:
        return "0"
    d = max(0, digits - 1 - math.floor(math.log10(abs(x))))
    return f"{x:.{d}f}"


def rows_from(res: dict[str, Any], sz: Sizes) -> list[dict[str, Any]]:
    out = []
    th, co = res.get("throughput"), res.get("core")
    if th:
        sv, nv, po = th["service"], th["navigator"], th["parse_only"]
        out.append(row(
            "1a", "ingest + filter in process (pymavlink parse, adapter, navigator, output encoding)",
            sv["per_cpu_s"], "IMU samples / CPU-s", "navigator alone, same samples", nv["per_cpu_s"],
            f"wall: {_n(sv['per_s'])} vs {_n(nv['per_s'])} /s; pymavlink parsing alone {_n(po['per_cpu_s'])} "
            f"/CPU-s; paper scenario {sz.core_s:.0f} s, best of {th['repeat']}",
        ))  # fmt: skip
    if co:
        m, nav, fp = co["mechanization"], co["navigator_imu_path"], co["filterpy_predict"]
        out.append(row(
            "1b", f"navigator IMU path (strapdown + covariance propagation every {co['cov_interval_s'] * 1e3:.0f} ms)",
            nav["per_cpu_s"], "IMU samples / CPU-s", "plain filterpy 21-state predict per sample", fp["per_cpu_s"],
            f"wall: {_n(nav['per_s'])} vs {_n(fp['per_s'])} /s; strapdown alone {_n(m['per_cpu_s'])} /CPU-s",
        ))  # fmt: skip
    rp = res.get("replay")
    if rp:
        r, nv = rp["replay"], rp["navigator"]
        what = f"replay of a {rp['minutes']:g}-min 100 Hz simulator tlog (`companion replay` minus start-up)"
        runs = f"{rp['samples']:,} RAW_IMU, {rp['gps_fixes']} GPS; best of {rp.get('repeat', 1)}"
        out.append(row("2a", what + ", wall clock", r["per_s"], "IMU samples/s", "navigator alone, same samples",
                       nv["per_s"], runs))  # fmt: skip
        out.append(row("2b", what + ", per CPU second (single-threaded)", r["per_cpu_s"], "IMU samples / CPU-s",
                       "navigator alone, same samples", nv["per_cpu_s"],
                       f"{r['wall_s'] / r['cpu_s']:.1f} s of wall clock per CPU second on this machine"))  # fmt: skip
    for key, id_ in (("latency_100", "3a"), ("latency_400", "3b")):
        s = res.get(key)
        if s:
            lat = s["latency_ms"]
            out.append(row(
                id_, f"RAW_IMU → ATTITUDE latency, {s['imu']['rate_hz']:.0f} Hz IMU, real time, loopback UDP",
                [lat["median"], lat["p99"]], "ms (median / p99)", notes=f"{lat['n']:,} estimates (ATTITUDE 50 Hz, "
                f"VISION_POSITION_ESTIMATE 30 Hz) matched to the RAW_IMU of their stamp over {sz.latency_s:g} s",
            ))  # fmt: skip
    cam = res.get("camera")
    if cam:
        rl = cam["received_latency_ms"]
        what = (f"camera worker path, {cam['width']}×{cam['height']} (LK track, forward–backward check, re-detect, "
                "undistort, encode, Zenoh put)")  # fmt: skip
        lk = "cv2.calcOpticalFlowPyrLK forward pass alone, same points"
        out.append(row(
            "4a", what + ", wall clock", cam["frames_per_s"], "frames/s", lk, cam["lk_forward_frames_per_s"],
            f"{cam['opencv_threads']} OpenCV threads; median {cam['tracks_median']:.0f} tracks; {cam['frames']} "
            f"frames, best of {cam['repeat']}; image → subscriber median {_n(rl['median'])} ms, p99 {_n(rl['p99'])} ms",
        ))  # fmt: skip
        out.append(row(
            "4b", what + ", per CPU second (all threads)", cam["frames_per_cpu_s"], "frames / CPU-s", lk,
            cam["lk_forward_frames_per_cpu_s"], f"{cam['cpu_ms_per_frame']:.1f} vs "
            f"{cam['lk_forward_cpu_ms_per_frame']:.1f} ms CPU/frame (Zenoh's threads included); one re-detection "
            f"(goodFeaturesToTrack) {cam['gftt_ms']:.1f} ms",
        ))  # fmt: skip
    rs = res.get("resources")
    if rs:
        load = f"{rs['imu_rate_hz']:.0f} Hz IMU + {rs['camera_rate_hz']:.0f} Hz tracks, real time"
        out.append(row(
            "5a", f"`companion run` CPU, {load} (Zenoh and recording on)", rs["cpu_percent"], "% of one core",
            notes=f"over {rs['window_s']:.0f} s, from {rs['warmup_s']:.0f} s after the simulator started; "
            f"companion-sitl {rs['sitl_cpu_percent']:.1f} %; {rs['vision_fused']} vision updates fused",
        ))  # fmt: skip
        idle = rs.get("rss_mb_idle")
        out.append(row(
            "5b", f"`companion run` RSS, {load}", rs["rss_mb_mean"], "MiB",
            notes=f"growth {rs['rss_growth_mb']:+.2f} MiB over the {rs['window_s']:.0f} s (max "
            f"{rs['rss_mb_max']:.1f}); {_n(idle)} MiB running before the simulator started",
        ))  # fmt: skip
    pe = res.get("peer")
    if pe:
        o, p = pe["ours"], pe["pyins"]
        r = row(
            "6", f"GPS/INS run time per IMU sample on the real car drive (first {pe['duration_s']:.0f} s, 1 Hz GPS "
            "with outages), CPU time", o["cpu_us_per_sample"], "µs / IMU sample",
            "pyins 1.0.1 feedback EKF, same samples, fixes, initial state", p["cpu_us_per_sample"],
            f"wall: {_n(o['us_per_sample'])} vs {_n(p['us_per_sample'])} µs; {o['samples']:,} samples from "
            f"{pe['filters_start_s']:.0f} s; pyins' numba compiled beforehand (untimed)",
        )  # fmt: skip
        r["ratio_note"] = f"pyins {1 / r['ratio']:.0f}× ours"
        out.append(r)
    elif "peer_skipped" in res:
        out.append(row("6", "GPS/INS run time per IMU sample, ours against pyins", None, "µs / IMU sample",
                       "pyins", None, res["peer_skipped"]))  # fmt: skip
    vl = res.get("vision_latency")
    for key, id_, what in (("frames", "7a", "rendered 640×480 frames → `companion camera` (OpenCV tracker)"),
                           ("tracks", "7b", "ideal tracks from the simulator")):  # fmt: skip
        r = (vl or {}).get(key)
        if r:
            lat, cam = r["latency_ms"], r.get("camera")
            worker = (f"; worker {cam['tracks_per_frame']} tracks/frame, tracking {cam['tracking_ms_median']:.1f} "
                      "ms/frame" if cam else "")  # fmt: skip
            out.append(row(
                id_, f"frame time → vision fusion in `companion run`, {what}, {r['speedup']:g}× real time",
                [lat["median"], lat["p99"]], "ms (median / p99)",
                notes=f"{lat['n']} fused updates over {r['seconds']:g} s of the paper flight (RAW_IMU of the frame's "
                f"time received → update done){worker}",
            ))  # fmt: skip
    pr = res.get("replay_process")
    if pr:
        o, p = pr["process"], pr["pyins"]
        out.append(row(
            "8", f"the whole `companion replay FLIGHT.tlog --csv` process, {pr['seconds']:g} s flight at "
            f"{pr['rate_hz']:g} Hz IMU, start-up included, wall clock", o["per_s"], "IMU samples/s",
            "pyins' filter alone (its run time only), same flight", p["per_s"],
            f"{pr['samples']:,} RAW_IMU in {o['wall_s']:.2f} s wall, {o['cpu_s']:.2f} CPU s; pyins on "
            f"{p['samples']:,} samples, numba compiled beforehand; best of {pr['repeat']}; targets ≥ 40,000/s, ≥ 50×",
        ))  # fmt: skip
    ba = res.get("batch")
    if ba:
        b = ba["best"]
        out.append(row(
            "9", f"`companion replay DIR` on {ba['logs']} logs of {ba['seconds']:g} s, --jobs {ba['jobs']} (Dask "
            "LocalCluster), whole process, wall clock", b["jobs"]["wall_s"], "s", "the same, serial",
            b["serial"]["wall_s"], f"CPU {b['jobs']['cpu_s']:.1f} vs {b['serial']['cpu_s']:.1f} s (workers included); "
            f"median ratio of {len(ba['pairs'])} pair(s) {ba['median_ratio']:.2f}; target ≤ 0.6",
        ))  # fmt: skip
    st = res.get("startup")
    if st:
        base, run = st["times"]["python -c pass (baseline)"], st["run"]
        out.append(row(
            "10a", "`companion run` from exec to its first HEARTBEAT (link open, waiting for the autopilot), wall",
            run["first_heartbeat_s"], "s", "`python -c pass`", base["wall_s"],
            f"{run['first_heartbeat_cpu_s']:.2f} CPU s by then; target ≤ 0.7 s; best of {st['repeat']}",
        ))  # fmt: skip
        out.append(row(
            "10b", "`companion run` from exec to its loop (navigation core loaded, kernel from its cache), wall",
            run["loop_s"], "s", "`python -c pass`", base["wall_s"], f"{run['loop_cpu_s']:.2f} CPU s",
        ))  # fmt: skip
        rp = st["times"]["companion replay path (cli, replay, service)"]
        out.append(row(
            "10c", "import of the `companion replay` path (cli, replay, service: all a replay needs before its loop), "
            "CPU", rp["cpu_s"], "CPU s", "`python -c pass`", base["cpu_s"],
            f"wall {rp['wall_s']:.2f} s; target: the loop within 0.5 s",
        ))  # fmt: skip
        if "replay" in st:
            lp = st["replay"]
            out.append(row(
                "10d", "`companion replay` from exec to its loop (its first Kalman update, a 30 s tlog), wall",
                lp["loop_s"], "s", "`python -c pass`", base["wall_s"],
                f"{lp['loop_cpu_s']:.2f} CPU s by then; target ≤ 0.5 s; best of {st['repeat']}",
            ))  # fmt: skip
    return out


def table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| # | measurement | figure | unit | baseline / peer, same run | its figure | ratio | notes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f = r["figure"]
        fig = " / ".join(_n(x) for x in f) if isinstance(f, list) else _n(f)
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2g}" if r["ratio"] < 0.1 else f"{r['ratio']:.2f}"
        if r["ratio_note"]:
            ratio += f" ({r['ratio_note']})"
        lines.append(
            f"| {r['id']} | {r['measurement']} | {fig} | {r['unit']} | {r['baseline'] or '—'} | "
            f"{_n(r['baseline_figure']) if r['baseline'] else '—'} | {ratio or '—'} | {r['notes']} |"
        )
    return "\n".join(lines)


# -- running ----------------------------------------------------------------------------------------------------
def run(sz: Sizes, progress=lambda s: print(s, file=sys.stderr, flush=True)) -> dict[str, Any]:
    """Every benchmark at sizes ``sz``: a dict of their results. The in-process CPU-time ones come first, the
    camera (its Zenoh sessions leave threads behind) and the ones with processes last."""
    import batch
    import camera
    import peer
    import replay
    import replay_process
    import service
    import startup
    import vision_latency
    from run import core

    res: dict[str, Any] = {}
    steps = [
        ("core", "1b navigator IMU path, filterpy baseline", lambda: core(sz.repeat, sz.core_s)),
        ("throughput", "1a ingest + filter in process", lambda: service.throughput(sz.repeat, sz.core_s)),
        ("replay", f"2 replay of a {sz.replay_min:g}-min tlog", lambda: replay.bench(sz.replay_min, sz.repeat)),
    ]
    if peer.data_available():
        steps.append(("peer", f"6 ours and pyins on {sz.peer_s:g} s of the car drive", lambda: peer.bench(sz.peer_s)))
    else:
        res["peer_skipped"] = "not run: the rtk_drive dataset was not found (make data)"
    steps += [
        ("camera", f"4 camera worker, {sz.camera_frames} frames", lambda: camera.bench(sz.camera_frames,
                                                                                         sz.camera_repeat)),
        ("latency_100", f"3a latency at 100 Hz, {sz.latency_s:g} s", lambda: service.latency(100.0, sz.latency_s,
                                                                                             sz.latency_after_s)),
        ("latency_400", f"3b latency at 400 Hz, {sz.latency_s:g} s", lambda: service.latency(400.0, sz.latency_s,
                                                                                             sz.latency_after_s)),
        ("resources", f"5 companion run CPU/RSS, {sz.resources_warmup_s:g} + {sz.resources_s:g} s real time",
         lambda: service.resources(sz.resources_s, sz.resources_warmup_s)),
        ("vision_latency", f"7 frame time → fusion, frames and tracks, {sz.vision_s:g} s at {sz.vision_speedup:g}×",
         lambda: vision_latency.bench(sz.vision_s, sz.vision_speedup)),
        ("replay_process", f"8 the whole replay process, {sz.process_s:g} s at {sz.process_rate_hz:g} Hz, and pyins",
         lambda: replay_process.bench(sz.process_s, sz.process_rate_hz, sz.process_repeat, sz.process_peer_s)),
        ("batch", f"9 a batch of {sz.batch_logs} logs, --jobs 2 and serial",
         lambda: batch.bench(sz.batch_logs, sz.batch_s, sz.batch_repeat)),
        ("startup", "10 start-up", lambda: startup.bench(sz.startup_repeat)),
    ]  # fmt: skip
    errors: dict[str, str] = {}
    for key, what, fn in steps:
        t0 = time.perf_counter()
        progress(f"bench: {what} ...")
        try:
            r = fn()
        except Exception as e:  # one failed benchmark does not lose the others; reported, exit status 1
            errors[key] = f"{what}: {type(e).__name__}: {e}"
            progress(f"bench:   FAILED: {errors[key]}")
            continue
        if key.startswith("latency"):  # the simulator's whole score: keep what the table uses
            r = {k: r.get(k) for k in ("latency_ms", "imu", "rates_hz", "received", "duration_s", "score_after_s")}
        res[key] = r
        progress(f"bench:   {time.perf_counter() - t0:.1f} s")
    if errors:
        res["errors"] = errors
    return res


def parse_sets(items: list[str], sz: Sizes) -> Sizes:
    fields = {f.name: f for f in dataclasses.fields(Sizes)}
    kw = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"bench/suite.py: error: --set {item!r}: expected NAME=VALUE with NAME one of "
                             f"{', '.join(fields)}")  # fmt: skip
        try:
            kw[name] = int(value) if fields[name].type in (int, "int") else float(value)
        except ValueError:
            raise SystemExit(f"bench/suite.py: error: --set {item!r}: not a number") from None
    return dataclasses.replace(sz, **kw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, about one minute (a smoke run)")
    ap.add_argument("--json", type=Path, metavar="OUT", help="write every figure as JSON here")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override one size")
    a = ap.parse_args(argv)
    sz = parse_sets(a.set, QUICK if a.quick else Sizes())
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    m = machine()
    res = run(sz)
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    rows = rows_from(res, sz)
    print(header(m, load0, load1, a.quick, wall))
    print()
    print(table(rows))
    for msg in res.get("errors", {}).values():
        print(f"\nFAILED {msg}")
    if a.json:
        doc = {"machine": m, "load_average_start": load0, "load_average_end": load1, "quick": a.quick,
               "sizes": dataclasses.asdict(sz), "suite_s": wall, "rows": rows, "results": res}  # fmt: skip
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 1 if res.get("errors") else 0


if __name__ == "__main__":
    sys.exit(main())
