"""Helpers shared by the bench scripts: timing, free loopback ports, processes that are always stopped, /proc."""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from sitl.procs import SERVICE_READY_LINE, free_port, process, stop, wait_for_line  # noqa: F401  (imported from here)

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")


def timed(fn: Callable[[], object], repeat: int = 1) -> dict[str, float]:
    """Best wall-clock and best CPU time (this whole process, all threads) of ``repeat`` calls of ``fn`` [s]."""
    wall, cpu = float("inf"), float("inf")
    for _ in range(max(1, repeat)):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return {"wall_s": wall, "cpu_s": cpu}


def bench_parser(doc: str, repeat: int = 3, repeat_help: str = "best of this many runs") -> argparse.ArgumentParser:
    """The command line of a bench script: described by its docstring's first line, with ``--repeat``."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=repeat, help=f"{repeat_help} (default {repeat})")
    return ap


def machine_line() -> str:
    """What the figures were measured on, and how loaded it was (the machine may be shared)."""
    proc = f" {platform.processor()}" if platform.processor() else ""
    return (f"machine: {platform.machine()}{proc} python {platform.python_version()}, "
            f"load average {os.getloadavg()[0]:.1f}")  # fmt: skip


def rates(n: int, t: dict[str, float]) -> dict[str, float]:
    """Items per wall-clock second and per CPU second from :func:`timed`'s times (kept alongside)."""
    return {"per_s": n / t["wall_s"], "per_cpu_s": n / t["cpu_s"], **t}


def console(name: str) -> str:
    """The console script ``name`` of this environment (``companion``, ``companion-sitl``)."""
    return str(BIN / name)


def wait_started(p: subprocess.Popen, log: Path, lines: int = 2, timeout_s: float = 15.0) -> bool:
    """Wait until ``log`` has ``lines`` lines (``companion run`` logs its configuration, then a first summary when
    its event loop runs) or ``timeout_s`` passed; False if it timed out. Raises if the process ended."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if p.poll() is not None:
            raise RuntimeError(f"{p.args[0]} ended with {p.returncode}: {log.read_text()[-1000:]}")
        with contextlib.suppress(OSError):
            if log.read_text(errors="replace").count("\n") >= lines:
                return True
        time.sleep(0.05)
    return False


def proc_cpu_s(pid: int) -> float:
    """User + system CPU time of a process, all its threads [s] (/proc/<pid>/stat, fields 14 and 15)."""
    with open(f"/proc/{pid}/stat") as f:
        stat = f.read()
    fields = stat[stat.rfind(")") + 2 :].split()  # from field 3 (state) on
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def proc_memory_kb(pid: int) -> dict[str, int]:
    """Resident memory of a process [kB] from /proc/<pid>/status: VmRSS and its parts RssAnon, RssFile and
    RssShmem, as ``rss``, ``anon``, ``file``, ``shmem`` (raises OSError once the process has gone)."""
    keys = {"VmRSS": "rss", "RssAnon": "anon", "RssFile": "file", "RssShmem": "shmem"}
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            name, _, rest = line.partition(":")
            if name in keys:
                out[keys[name]] = int(rest.split()[0])
    return out


def proc_rss_mb(pid: int) -> float:
    """Resident set size of a process [MiB] (/proc/<pid>/status VmRSS)."""
    rss = proc_memory_kb(pid).get("rss")
    if rss is None:
        raise RuntimeError(f"no VmRSS for pid {pid}")
    return rss / 1024.0
