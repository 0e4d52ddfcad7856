"""Start-up: what a fresh interpreter spends importing the `companion run` and `companion replay` paths.

    python bench/startup.py [--repeat 5]

Each figure is the best of ``--repeat`` fresh interpreters, wall clock and CPU (user + system of the child), and
is printed as a ratio against ``python -c pass`` measured in the same run: on a shared machine the absolute
seconds move with the load, the ratio much less. Then `companion run` itself from exec: to its first HEARTBEAT on
a loopback UDP link (it waits for the autopilot from then on, the navigation core loading on a thread) and to its
loop; and `companion replay` itself from exec to its loop (its first Kalman update: every IMU sample before it
integrated, filterpy not yet imported) on a 30 s simulated tlog. The last rows split the run path's import
(``-X importtime``, cumulative microseconds of one import) into its heaviest parts.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PATHS: dict[str, str] = {
    "python -c pass (baseline)": "pass",
    "import numpy": "import numpy",
    "companion run path (cli, config, service)": (
        "import companion.cli, companion.onboard.config, companion.onboard.logsetup, companion.onboard.service"
    ),
    "companion replay path (cli, replay, service)": (
        "import companion.cli, companion.record.replay, companion.onboard.service"
    ),
    # The compiled per-sample kernel: numba, its CPU target (which imports scipy.linalg for its BLAS check) and the
    # kernel loaded from its cache
    "the compiled kernel (import companion.nav.strapdown)": "import companion.nav.strapdown",
    "import numba (alone)": "import numba",
    "import scipy.linalg (alone)": "import scipy.linalg",
    "import filterpy.kalman (alone)": "import filterpy.kalman",
    "import scipy.stats (alone)": "import scipy.stats",
}

# -X importtime rows of the run path reported as parts of it (cumulative: each includes what it imports first).
PARTS = ("companion.onboard.service", "companion.nav.navigator", "filterpy", "scipy.stats", "scipy.linalg",
         "pymavlink.mavutil", "pymavlink.dialects.v20.ardupilotmega", "numpy", "companion.adapters.tracks_codec",
         "google.protobuf", "companion.nav.strapdown", "numba")  # fmt: skip

# `companion replay LOG` in-process, stopped at its first Kalman update: prints the CPU seconds of the process by then
REPLAY_LOOP = r"""
import os, sys
import companion.nav.covariance as cov
def first_update(self, *args):
    t = os.times()
    print(t.user + t.system, flush=True)
    os._exit(0)
cov.Covariance.update = first_update
import companion.cli
sys.exit(companion.cli.main(["replay", sys.argv[1], "--quiet", "--imu-profile", "paper-raw-imu"]))
"""


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}


def fresh(code: str, repeat: int) -> dict[str, float]:
    """Best wall-clock and best CPU seconds of ``repeat`` fresh interpreters running ``code``."""
    wall, cpu = float("inf"), float("inf")
    for _ in range(max(1, repeat)):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, env=_env(), cwd=ROOT)
        wall = min(wall, time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = min(cpu, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
    return {"wall_s": wall, "cpu_s": cpu}


def import_parts(code: str) -> dict[str, float]:
    """Cumulative import seconds of :data:`PARTS` in one ``-X importtime`` run of ``code``."""
    r = subprocess.run([sys.executable, "-X", "importtime", "-c", code], check=True, env=_env(), cwd=ROOT,
                       capture_output=True, text=True)  # fmt: skip
    out: dict[str, float] = {}
    for line in r.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cum, name = (f.strip() for f in line.split(":", 1)[1].split("|"))
        if name in PARTS and name not in out and cum.isdigit():
            out[name] = int(cum) / 1e6
    return out


def run_start(repeat: int) -> dict[str, float]:
    """``companion run`` from exec: to its first HEARTBEAT on the wire (the link open, the autopilot awaited) and to
    its loop (the log's "per-sample kernel:" line, the navigation core loaded); the best of ``repeat`` starts."""
    import socket

    from benchlib import proc_cpu_s

    first_hb, loop, hb_cpu, loop_cpu = (float("inf"),) * 4
    for _ in range(max(1, repeat)):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock, tempfile.TemporaryDirectory() as d:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
            log = Path(d) / "run.log"
            cmd = [sys.executable, "-m", "companion.cli", "run", "--link", f"udpout:127.0.0.1:{port}", "--no-zenoh",
                   "--no-record"]  # fmt: skip
            with log.open("w") as out:
                t0 = time.perf_counter()
                p = subprocess.Popen(cmd, env=_env(), cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
            try:
                sock.settimeout(60.0)
                sock.recvfrom(2048)
                first_hb = min(first_hb, time.perf_counter() - t0)
                hb_cpu = min(hb_cpu, proc_cpu_s(p.pid))
                while "per-sample kernel:" not in log.read_text() and p.poll() is None:
                    time.sleep(0.005)
                loop = min(loop, time.perf_counter() - t0)
                loop_cpu = min(loop_cpu, proc_cpu_s(p.pid))
            finally:
                p.terminate()
                p.wait(timeout=30)
    return {"first_heartbeat_s": first_hb, "first_heartbeat_cpu_s": hb_cpu, "loop_s": loop, "loop_cpu_s": loop_cpu}


def replay_start(repeat: int) -> dict[str, float]:
    """``companion replay`` from exec to its loop (its first Kalman update) on a 30 s simulated tlog, the best of
    ``repeat`` starts: wall clock from outside, CPU seconds of the process by then."""
    from replay import write_tlog

    wall = cpu = float("inf")
    with tempfile.TemporaryDirectory() as d:
        tlog = Path(d) / "flight.tlog"
        write_tlog(tlog, 0.5)
        for _ in range(max(1, repeat)):
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-c", REPLAY_LOOP, str(tlog)], env=_env(), cwd=ROOT, check=True,
                               capture_output=True, text=True)  # fmt: skip
            wall = min(wall, time.perf_counter() - t0)
            cpu = min(cpu, float(r.stdout.split()[-1]))
    return {"loop_s": wall, "loop_cpu_s": cpu}


def bench(repeat: int = 5) -> dict:
    times = {name: fresh(code, repeat) for name, code in PATHS.items()}
    return {"repeat": repeat, "times": times, "parts": import_parts(PATHS["companion run path (cli, config, service)"]),
            "run": run_start(repeat), "replay": replay_start(repeat)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="best of this many fresh interpreters (default 5)")
    a = ap.parse_args()
    r = bench(a.repeat)
    base = r["times"]["python -c pass (baseline)"]
    print(f"machine: {platform.machine()} python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}")
    print(f"best of {r['repeat']} fresh interpreters      wall s   CPU s   CPU / baseline")
    for name, t in r["times"].items():
        print(f"{name:<46} {t['wall_s']:6.2f}  {t['cpu_s']:6.2f}   {t['cpu_s'] / base['cpu_s']:6.1f}")
    run = r["run"]
    print(f"companion run, exec → first HEARTBEAT sent (waiting for the autopilot): {run['first_heartbeat_s']:5.2f} s "
          f"wall, {run['first_heartbeat_cpu_s']:5.2f} CPU s (target ≤ 0.7 s)")
    print(f"companion run, exec → its loop (the navigation core loaded):           {run['loop_s']:5.2f} s "
          f"wall, {run['loop_cpu_s']:5.2f} CPU s")
    rp = r["replay"]
    print(f"companion replay, exec → its loop (first Kalman update, 30 s tlog):   {rp['loop_s']:5.2f} s "
          f"wall, {rp['loop_cpu_s']:5.2f} CPU s (target ≤ 0.5 s)")
    print("parts of the run path's import (-X importtime, cumulative, one run):")
    total = r["parts"].get("companion.onboard.service", float("nan"))
    for name, s in sorted(r["parts"].items(), key=lambda kv: -kv[1]):
        print(f"  {name:<44} {s:6.2f} s  ({100 * s / total:4.0f}% of the service's import)")


if __name__ == "__main__":
    main()
