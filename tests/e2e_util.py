"""Helpers for end-to-end tests: free ports, processes that are always stopped, a pty pair relay."""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import tty
from collections.abc import Iterator
from pathlib import Path

BIN = Path(sys.executable).parent


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def sitl_cmd(*args: str) -> list[str]:
    """The companion-sitl command (the console script, or the module when the script is not installed)."""
    exe = BIN / "companion-sitl"
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "sitl.cli", *args]


@contextlib.contextmanager
def process(args: list[str], log: Path) -> Iterator[subprocess.Popen]:
    """Start a process with output to ``log``; SIGTERM (then SIGKILL) on exit, whatever happens."""
    f = log.open("w")
    p = subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        yield p
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        f.close()


@contextlib.contextmanager
def pty_pair() -> Iterator[tuple[str, str]]:
    """Two pseudo-terminals joined back to back (like ``socat pty pty``): bytes written to one come out of the
    other. Yields the two device paths."""
    m1, s1 = os.openpty()
    m2, s2 = os.openpty()
    for fd in (s1, s2):
        tty.setraw(fd)
    stop = threading.Event()

    def relay() -> None:
        while not stop.is_set():
            r, _, _ = select.select([m1, m2], [], [], 0.05)
            for src in r:
                dst = m2 if src == m1 else m1
                try:
                    data = os.read(src, 65536)
                    os.write(dst, data)
                except OSError:
                    pass

    t = threading.Thread(target=relay, daemon=True)
    t.start()
    try:
        yield os.ttyname(s1), os.ttyname(s2)
    finally:
        stop.set()
        t.join(timeout=1)
        for fd in (m1, s1, m2, s2):
            with contextlib.suppress(OSError):
                os.close(fd)
