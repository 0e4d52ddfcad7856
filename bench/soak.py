"""Soak: a long simulated flight through the live chain, checked for leaks, drops, rates and replay identity.

    python bench/soak.py --minutes 60 --imu-rate 400 --out out/soak [--speedup 8] [--link udp|tcp] [--seed 1]

``companion-sitl`` (the paper scenario stretched to MINUTES, IMU at IMU_RATE, ideal feature tracks at 10 Hz over
Zenoh) and ``companion run`` (recording to MCAP) run as separate processes on loopback, from a copy of companion/
and sitl/ taken at the start (OUT/src), so that a flight and its replay run the same code while the working tree
is being edited. While it flies, the service's VmRSS (with its parts RssAnon and RssShmem) and CPU time are
sampled from /proc every SAMPLE_S of wall time, against the simulator's sim time (its status line). The
service's health snapshots in the recording (every second: counters, buffer sizes) give counter and buffer
growth. Then ``companion replay`` replays the recording, and every ATTITUDE and VISION_POSITION_ESTIMATE it
produces is compared with what the service sent live. Prints a table and the checks, writes OUT/soak.json and
OUT/rss.csv; exit status 1 when a check fails (``--analyse`` checks a flight already in OUT again).

RSS: growth of VmRSS from the first sample after warm-up (the first WARMUP of the flight, default 10%) to the last
one while streaming, against 5 MB per simulated hour (at least ``--rss-floor-mb``: RSS moves by about ±0.6 MB
between 3-minute runs, so a short run needs a floor). RssShmem must stay under 1 MB: the service's Zenoh session
has shared memory off (``zenoh.shared_memory``); with it on, the first track message of 3 KiB or more maps the
simulator's 16 MiB pool into the service (+17 MB of VmRSS at sim 803 s with seed 1, and +2 MB of Zenoh's own).

Speed: over UDP the kernel drops what the service has not read once its socket buffer is full; the service asks
for 4 MiB (``link.udp_rcvbuf_bytes``; Linux grants 8 MiB of accounting, about 10,000 RAW_IMU datagrams: 25 s /
SPEEDUP of stall at 400 Hz, against 0.64 s with the kernel's default) and reports the kernel's drop count in its
health. Over TCP pymavlink writes non-blocking and ignores ``send``'s result, so there is no backpressure either,
but loopback TCP buffers hold megabytes. ``--speedup 0`` (unpaced) is allowed and shows what the service cannot
keep up with.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable
from itertools import pairwise, zip_longest
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]
from benchlib import (  # noqa: E402
    BIN,
    ROOT,
    SERVICE_READY_LINE,
    free_port,
    proc_cpu_s,
    proc_memory_kb,
    process,
    wait_for_line,
)
from soak_checks import (  # noqa: E402  (the verdict and the table; LATE_NAMES, queue_caps read by tests/test_soak.py)
    LATE_NAMES,  # noqa: F401
    MAX_SUPERSEDED,
    OUTPUTS,
    RSS_LIMIT_MB_PER_HOUR,
    checks,
    queue_caps,  # noqa: F401
    summary,
)

from companion.onboard.health import RX, TX  # noqa: E402
from companion.onboard.recording_channels import recorded_outputs  # noqa: E402

PACKAGES = ("companion", "sitl")  # copied to OUT/src at the start of a flight
_SIM_LINE = re.compile(rb"^sim\s+([0-9.]+) s", re.M)
_SUMMARY_RX = re.compile(rb"\| imu \S+Hz rx (\d+)|: imu \S+Hz rx (\d+)")


@dataclasses.dataclass
class Flight:
    """What is flown: the scenario's length, the IMU rate, the pacing and the link."""

    minutes: float = 60.0
    imu_rate_hz: float = 400.0
    speedup: float = 8.0  # sim seconds per wall second; 0: unpaced
    link: str = "udp"  # udp | tcp, on loopback
    seed: int = 1
    sample_s: float = 1.0  # RSS and CPU sampling interval [wall s]
    warmup_frac: float = 0.1  # warm-up, as a fraction of the flight
    timeout_factor: float = 4.0  # the flight fails after this many times its paced wall time (+ 120 s)

    @property
    def duration_s(self) -> float:
        return 60.0 * self.minutes

    @property
    def warmup_s(self) -> float:
        return self.warmup_frac * self.duration_s


# ---- processes and sources ----------------------------------------------------------------------------------
def memory_kb(pid: int) -> dict[str, int]:
    """:func:`benchlib.proc_memory_kb`, empty once the process has gone."""
    with contextlib.suppress(OSError):
        return proc_memory_kb(pid)
    return {}


class LogFollower:
    """The newest value of a pattern in a growing log (the simulator's sim time, the service's IMU count)."""

    def __init__(self, log: Path, pattern: re.Pattern[bytes]) -> None:
        self.log, self.pattern, self.pos, self._tail = log, pattern, 0, b""
        self.value: float | None = None
        self.count = 0  # matches so far

    def poll(self) -> float | None:
        with contextlib.suppress(OSError), self.log.open("rb") as f:
            f.seek(self.pos)
            data = f.read()
            self.pos += len(data)
            text = self._tail + data
            cut = text.rfind(b"\n") + 1
            self._tail = text[cut:]
            for m in self.pattern.finditer(text[:cut]):
                self.value = float(next(g for g in m.groups() if g is not None))
                self.count += 1
        return self.value


def wait_drained(follower: LogFollower, timeout_s: float, interval_s: float = 1.0) -> bool:
    """Wait until two service summaries in a row report the same IMU count (the service has read everything
    that was sent); False after ``timeout_s``."""
    end, last, n = time.monotonic() + timeout_s, follower.poll(), follower.count
    while time.monotonic() < end:
        time.sleep(interval_s * 0.5)
        rx = follower.poll()
        if follower.count == n:  # no new summary yet
            continue
        if rx is not None and rx == last:
            return True
        last, n = rx, follower.count
    return False


def tree_hash(root: Path) -> str:
    """SHA-256 over the Python sources of companion/ and sitl/ under ``root``."""
    h = hashlib.sha256()
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def source_env(out: Path) -> dict:
    """The environment that runs the processes from OUT/src (ahead of the editable install on PYTHONPATH)."""
    old = os.environ.get("PYTHONPATH")
    return os.environ | {"PYTHONPATH": str(out / "src") + (os.pathsep + old if old else "")}


def snapshot_source(out: Path) -> str:
    """Copy companion/ and sitl/ to OUT/src, which the service, the simulator and the replay then import (they
    run in OUT, with :func:`source_env`): a flight and its replay half an hour later run the same code even while
    the working tree is being edited. Returns the sources' hash."""
    src = out / "src"
    shutil.rmtree(src, ignore_errors=True)
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return tree_hash(src)


# ---- recordings -----------------------------------------------------------------------------------------------
def compare_outputs(live: Iterable[tuple[str, tuple]], replay: Iterable[tuple[str, tuple]] | None, after_s: float):
    """Replay identity (every output equal, in order, and as many) and the live output rates on their own stamps
    (sensor time) over t ≥ ``after_s``: count / span and the largest interval. ``replay`` None: rates only."""
    stamps: dict[str, list[float]] = {k: [] for k in OUTPUTS}
    n = mismatches = 0
    first_mismatch = None
    for a, b in zip_longest(live, replay if replay is not None else ()):
        if a is not None:
            kind, vals = a
            stamps[kind].append(vals[0] * (1e-3 if kind == "ATTITUDE" else 1e-6))  # time_boot_ms / usec
            n += 1
        if replay is not None and a != b:
            mismatches += 1
            if first_mismatch is None:
                first_mismatch = {"index": n, "live": repr(a)[:300], "replay": repr(b)[:300]}
    rates = {}
    for kind, ts in stamps.items():
        sel = [t for t in ts if t >= after_s]
        span = sel[-1] - sel[0] if len(sel) > 1 else 0.0
        gaps = [y - x for x, y in pairwise(sel)]
        rates[kind] = {
            "n": len(ts),
            "rate_hz": (len(sel) - 1) / span if span > 0 else None,
            "max_interval_ms": max(gaps) * 1e3 if gaps else None,
        }
    out: dict = {"live_outputs": n, "rates": rates}
    if replay is not None:
        out.update(identical=mismatches == 0 and n > 0, mismatches=mismatches, first_mismatch=first_mismatch)
    return out


def health_series(path: Path) -> list[dict]:
    """The service's health snapshots in the recording (/health, every summary_interval_s), in order."""
    from mcap.reader import make_reader

    out = []
    with path.open("rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/health"]):
            with contextlib.suppress(ValueError):
                out.append(json.loads(m.data))
    return out


def _sim_time(h: dict) -> float | None:
    """Sensor time of a health snapshot: its newest aid-source record."""
    ts = [v.get("time_s") for v in (h.get("aid_sources") or {}).values() if v.get("time_s") is not None]
    return max(ts) if ts else None


def buffer_growth(series: list[dict], warmup_s: float, startup_snapshots: int = 10) -> dict:
    """Queue sizes (the service's ``queues`` health field) and counter names over the flight: the largest size
    of each queue before and after warm-up, and the counter names that first appear after it. Names seen in the
    first ``startup_snapshots`` snapshots (one a second: stream requests, ground-station values run on the host
    clock) count as known even when a fast flight has left its warm-up by then."""
    timed = [(t, h) for h in series if (t := _sim_time(h)) is not None]
    before = [h for t, h in timed if t < warmup_s]
    after = [h for t, h in timed if t >= warmup_s]
    res: dict = {"snapshots": len(series), "after_warmup": len(after)}
    if not after:
        return res

    def names(h: dict) -> set[str]:
        return set(h.get("service", {})) | {f"nav.{k}" for k in h.get("navigator", {})}

    known = set().union(*(names(h) for h in before + [h for _, h in timed[:startup_snapshots]]))
    res["new_counter_names_after_warmup"] = sorted(names(after[-1]) - known)
    q = [h["queues"] for h in after if h.get("queues")]
    if q:
        keys = list(q[-1])
        res["queues_max_before_warmup"] = {
            k: max(((h.get("queues") or {}).get(k, 0) for h in before), default=None) for k in keys
        }
        res["queues_max_after_warmup"] = {k: max(x.get(k, 0) for x in q) for k in keys}
        res["queues_last"] = q[-1]
    # Counters per second of sensor time after warm-up: what the input explains (IMU 400/s, ATTITUDE 50/s, ...).
    (t0, h0), (t1, h1) = next((t, h) for t, h in timed if t >= warmup_s), timed[-1]
    if t1 > t0:
        res["rates_per_sim_s"] = {
            k: (v - h0.get("service", {}).get(k, 0)) / (t1 - t0)
            for k, v in h1.get("service", {}).items()
            if k.startswith((RX, TX, "tracks."))
        }
    return res


# ---- the flight -------------------------------------------------------------------------------------------------
def write_config(out: Path, imu_rate: float) -> Path:
    """The service's configuration: the IMU rate requested, a summary and health snapshot every second, one
    recording file for the whole flight (so that it replays as one run; by default it rotates every 10 min),
    state (persisted parameters) inside OUT."""
    cfg = out / "soak.toml"
    cfg.write_text(
        f'state_directory = "{out}"\n'
        "summary_interval_s = 1.0\n"
        "[filter.imu]\n"
        'profile = "paper-raw-imu"\n'  # the paper scenario's IMU, as the simulator flies it
        "[imu]\n"
        f"rate_hz = {float(imu_rate)}\n"
        "[recording]\n"
        f'directory = "{out / "rec"}"\n'
        "max_file_mb = 100000.0\nmax_file_s = 1e7\nbudget_mb = 1e9\n"
    )
    return cfg


def soak(
    out: Path,
    flight: Flight | None = None,
    replay: bool = True,
    rss_floor_mb: float = 1.0,
    max_superseded: float = MAX_SUPERSEDED,
) -> dict:
    """Fly, sample, replay and check; returns the result (also written to OUT/soak.json)."""
    fly(out, flight or Flight())
    return analyse(out, replay, rss_floor_mb, max_superseded)


def fly(out: Path, fl: Flight) -> None:
    """The flight: both processes, RSS and CPU samples (OUT/rss.csv), the score, health and recording, and what
    the analysis needs to know about the run (OUT/run.json)."""
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    stale = ("health.json", "score.json", "run.json", "rss.csv", "replay.mcap", "replay.json", "soak.json")
    for old in [*(out / "rec").glob("*.mcap"), *(out / f for f in stale)]:  # nothing of an earlier flight is analysed
        old.unlink(missing_ok=True)
    mport = free_port(socket.SOCK_DGRAM if fl.link == "udp" else socket.SOCK_STREAM)
    zport, sport = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    # UDP: the service listens, the simulator sends to it. TCP: the simulator listens (and waits for its peer
    # before it streams), the service connects and retries every second until it is there.
    comp_link, sim_link = (
        (f"udpin:127.0.0.1:{mport}", f"udpout:127.0.0.1:{mport}")
        if fl.link == "udp"
        else (f"tcp:127.0.0.1:{mport}", f"tcpin:127.0.0.1:{mport}")
    )
    cfg = write_config(out, fl.imu_rate_hz)
    src_hash, env = snapshot_source(out), source_env(out)
    comp = [str(BIN / "companion"), "run", "--config", str(cfg), "--link", comp_link,
            "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--health-file", str(out / "health.json")]  # fmt: skip
    sim = [str(BIN / "companion-sitl"), "--scenario", "paper", "--duration", f"{fl.duration_s:g}",
           "--imu-rate", f"{fl.imu_rate_hz:g}", "--speedup", f"{fl.speedup:g}", "--seed", str(fl.seed),
           "--camera", "tracks", "--link", sim_link, "--zenoh-connect", f"tcp/127.0.0.1:{zport}",
           "--zenoh-listen", f"tcp/127.0.0.1:{sport}", "--score", str(out / "score.json")]  # fmt: skip
    paced_s = fl.duration_s / fl.speedup if fl.speedup > 0 else fl.duration_s / 2.0
    wall_limit = paced_s * fl.timeout_factor + 120.0
    clock = LogFollower(out / "sitl.log", _SIM_LINE)
    rx_log = LogFollower(out / "companion.log", _SUMMARY_RX)
    kw = {"cwd": out, "env": env}
    with (
        process(comp, out / "companion.log", stop_timeout_s=60.0, **kw) as cp,
        (out / "rss.csv").open("w") as csv,
    ):
        csv.write("wall_s,sim_s,rss_kb,cpu_s,anon_kb,file_kb,shmem_kb\n")
        wait_for_line(out / "companion.log", SERVICE_READY_LINE, cp)  # the service listens first
        if cp.poll() is not None:
            raise RuntimeError(f"companion run exited: {(out / 'companion.log').read_text()[-2000:]}")
        rss0 = memory_kb(cp.pid).get("rss")
        with process(sim, out / "sitl.log", stop_timeout_s=60.0, **kw) as sp:
            t0 = time.monotonic()
            while sp.poll() is None:
                if time.monotonic() - t0 > wall_limit:
                    raise RuntimeError(f"companion-sitl did not finish within {wall_limit:.0f} s")
                m = memory_kb(cp.pid)
                with contextlib.suppress(OSError):
                    c = proc_cpu_s(cp.pid)
                    if "rss" in m:
                        parts = ",".join(str(m.get(k, "")) for k in ("anon", "file", "shmem"))
                        csv.write(f"{time.monotonic() - t0:.2f},{clock.poll() or 0.0:.1f},{m['rss']},{c:.2f},{parts}\n")
                        csv.flush()
                time.sleep(fl.sample_s)
            wall_stream = time.monotonic() - t0
            sim_rc = sp.returncode
        drained = wait_drained(rx_log, 60.0 + fl.duration_s / 60.0)
        rss_idle = memory_kb(cp.pid).get("rss")
        cp.send_signal(signal.SIGTERM)
        comp_rc = cp.wait(timeout=120)
    run = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_avg": os.getloadavg(),
        "args": dataclasses.asdict(fl) | {"warmup_s": fl.warmup_s},
        "exit": {"sitl": sim_rc, "companion": comp_rc},
        "drained_before_stop": drained,
        "wall_stream_s": wall_stream,
        "rss_start_kb": rss0,
        "rss_after_stream_kb": rss_idle,
        "timeout_s": wall_limit,
        "source_sha256": src_hash,
        "working_tree_changed_during_flight": tree_hash(ROOT) != src_hash,
    }
    (out / "run.json").write_text(json.dumps(run, indent=2))


def replay_recording(out: Path, rec: Path, timeout_s: float) -> dict:
    """``companion replay REC --out OUT/replay.mcap`` from OUT/src; its exit status, wall time and file (reused by
    ``--analyse`` when it is there already)."""
    info, rep = out / "replay.json", out / "replay.mcap"
    if info.exists() and rep.exists():
        return json.loads(info.read_text())
    t1 = time.monotonic()
    r = subprocess.run([str(BIN / "companion"), "replay", str(rec), "--quiet", "--out", str(rep)],
                       capture_output=True, text=True, cwd=out, env=source_env(out), timeout=timeout_s)  # fmt: skip
    (out / "replay.log").write_text(r.stdout + r.stderr)
    res = {"exit": r.returncode, "wall_s": time.monotonic() - t1, "file": str(rep)}
    info.write_text(json.dumps(res))
    return res


def analyse(out: Path, replay: bool = True, rss_floor_mb: float = 1.0, max_superseded: float = MAX_SUPERSEDED):
    """Everything from OUT's files (a flight by :func:`fly`): the replay and its comparison, RSS, buffers,
    counters, rates and the checks; writes OUT/soak.json."""
    out = out.resolve()
    res: dict = json.loads((out / "run.json").read_text())
    duration, warmup_s = 60.0 * res["args"]["minutes"], res["args"]["warmup_s"]
    recs = sorted((out / "rec").glob("*.mcap"))
    res["recordings"] = [str(p) for p in recs]
    score = json.loads((out / "score.json").read_text()) if (out / "score.json").exists() else {}
    keys = ("duration_s", "wall_s", "speedup", "attitude", "velocity_rms_mps", "position_rms_m", "rates_hz",
            "latency_ms", "sent", "received", "camera")  # fmt: skip
    res["score"] = {k: score.get(k) for k in keys}
    texts: dict[str, int] = {}
    for st in score.get("statustext", []):
        texts[st["text"]] = texts.get(st["text"], 0) + 1
    res["statustext"] = texts
    res["health"] = json.loads((out / "health.json").read_text()) if (out / "health.json").exists() else {}
    samples = []
    for line in (out / "rss.csv").read_text().splitlines()[1:]:
        f = line.split(",")
        x = {"wall": float(f[0]), "sim": float(f[1]), "rss": int(f[2]), "cpu": float(f[3])}
        samples.append(x | {k: int(v) if v else None for k, v in zip(("anon", "file", "shmem"), f[4:7], strict=True)})
    res["rss"] = rss_summary(samples, warmup_s, duration, res["rss_start_kb"], res["rss_after_stream_kb"], rss_floor_mb)
    if len(recs) == 1:
        rep = None
        if replay:
            res["replay"] = replay_recording(out, recs[0], res["timeout_s"])
            rep = recorded_outputs(Path(res["replay"]["file"])) if res["replay"]["exit"] == 0 else None
        res["outputs"] = compare_outputs(recorded_outputs(recs[0]), rep, warmup_s)
        res["buffers"] = buffer_growth(health_series(recs[0]), warmup_s)
    res["checks"] = checks(res, duration, max_superseded)
    (out / "soak.json").write_text(json.dumps(res, indent=2, default=str))
    return res


def _series_growth(after: list[tuple[float, float]]) -> dict:
    """(sim s, MB) samples after warm-up: first, last, growth, peak, peak growth and a least-squares slope."""
    n = len(after)
    ms, mr = sum(t for t, _ in after) / n, sum(r for _, r in after) / n
    sxx = sum((t - ms) ** 2 for t, _ in after)
    slope = sum((t - ms) * (r - mr) for t, r in after) / sxx if sxx > 0 else 0.0  # MB per sim s
    peak = max(r for _, r in after)
    return {"warmup_mb": after[0][1], "end_mb": after[-1][1], "growth_mb": after[-1][1] - after[0][1],
            "peak_mb": peak, "peak_growth_mb": peak - after[0][1], "slope_mb_per_sim_hour": slope * 3600}  # fmt: skip


def rss_summary(samples: list[dict], warmup_s: float, duration: float, rss0, rss_idle, floor_mb: float) -> dict:
    """VmRSS at the start and after the stream; CPU; and after warm-up, for VmRSS (``rss``) and its parts RssAnon
    (``anon``) and RssShmem (``shmem``), the value at the end of warm-up and at the end of the stream, the growth in
    between, the peak and a least-squares slope (MB per simulated hour). The stream ends at the first sample at the
    last sim time: later ones (the simulator scoring, the service noticing the silence) are not the flight."""
    if samples:
        last = max(x["sim"] for x in samples)
        samples = samples[: next(i for i, x in enumerate(samples) if x["sim"] == last) + 1]
    res: dict = {
        "start_mb": rss0 / 1024 if rss0 else None,
        "after_stream_mb": rss_idle / 1024 if rss_idle else None,
        "samples": len(samples),
    }
    if len(samples) >= 2:
        x0, x1 = samples[0], samples[-1]
        res["cpu_percent"] = (
            100.0 * (x1["cpu"] - x0["cpu"]) / (x1["wall"] - x0["wall"]) if x1["wall"] > x0["wall"] else None
        )
        sim = x1["sim"] - x0["sim"]
        res["cpu_s_per_sim_s"] = (x1["cpu"] - x0["cpu"]) / sim if sim > 0 else None
    after = [x for x in samples if x["sim"] >= warmup_s]
    if len(after) >= 2:
        res["limit_mb"] = max(RSS_LIMIT_MB_PER_HOUR * max(duration - warmup_s, 0.0) / 3600.0, floor_mb)
        res["warmup_at_sim_s"], res["end_at_sim_s"] = after[0]["sim"], after[-1]["sim"]
        for key in ("rss", "anon", "shmem"):
            if all(x.get(key) is not None for x in after):
                res[key] = _series_growth([(x["sim"], x[key] / 1024) for x in after])
    return res


def main(argv: list[str] | None = None) -> int:
    d = Flight()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=d.minutes, help="simulated flight [min] (default 60)")
    ap.add_argument("--imu-rate", type=float, default=d.imu_rate_hz, help="IMU rate [Hz] (default 400)")
    ap.add_argument("--speedup", type=float, default=d.speedup, help="sim s per wall s, 0 = unpaced (default 8)")
    ap.add_argument("--link", choices=("udp", "tcp"), default=d.link, help="MAVLink link on loopback (default udp)")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--sample-s", type=float, default=d.sample_s, help="RSS sampling interval [wall s] (default 1)")
    ap.add_argument("--warmup", type=float, default=d.warmup_frac, help="warm-up, fraction of the flight (default 0.1)")
    ap.add_argument("--rss-floor-mb", type=float, default=1.0, help="smallest RSS growth limit [MB] (default 1)")
    ap.add_argument("--max-superseded", type=float, default=MAX_SUPERSEDED,
                    help=f"largest fraction of track messages superseded (default {MAX_SUPERSEDED})")  # fmt: skip
    ap.add_argument("--no-replay", action="store_true", help="skip the replay comparison")
    ap.add_argument("--analyse", action="store_true", help="do not fly: check the flight already in OUT again")
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    a = ap.parse_args(argv)
    if not a.analyse:
        if not (a.minutes > 0 and a.imu_rate > 0 and a.speedup >= 0 and 0 <= a.warmup < 1 and a.sample_s > 0):
            ap.error("--minutes, --imu-rate and --sample-s must be positive, --speedup ≥ 0, --warmup in [0, 1)")
        fl = Flight(a.minutes, a.imu_rate, a.speedup, a.link, a.seed, a.sample_s, a.warmup)
        fly(a.out, fl)
    res = analyse(a.out, not a.no_replay, a.rss_floor_mb, a.max_superseded)
    print(summary(res))
    print(f"\nwrote {a.out / 'soak.json'}")
    return 0 if all(ch["ok"] for ch in res["checks"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
