"""Processes, free loopback ports and serial pairs for runs that start the companion and the simulator: the
campaign, the benchmarks and the tests share these, so every process is stopped the same way whatever happens."""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A loopback port free for now (UDP by default; ``socket.SOCK_STREAM`` for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop(p: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGTERM, then SIGKILL of the process group after ``timeout_s``."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@contextlib.contextmanager
def process(
    args: list[str], log: Path | None = None, stop_timeout_s: float = 10.0, **popen_kw
) -> Iterator[subprocess.Popen]:
    """A process with its output to ``log`` (or discarded), in its own session, stopped (:func:`stop`) on exit
    from the block whatever happens in it. ``popen_kw`` go to :class:`subprocess.Popen` (``env``, ``cwd``)."""
    f = log.open("w") if log is not None else subprocess.DEVNULL
    try:
        p = subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT, start_new_session=True, **popen_kw)
        try:
            yield p
        finally:
            stop(p, stop_timeout_s)
    finally:
        if log is not None:
            f.close()  # type: ignore[union-attr]


@contextlib.contextmanager
def pty_pair() -> Iterator[tuple[str, str]]:
    """Two pseudo-terminals joined back to back (like ``socat pty pty``): bytes written to one come out of the
    other. Yields their device paths. A side that is closed and opened again (a serial link drop) is silent in
    between."""
    m1, s1 = os.openpty()
    m2, s2 = os.openpty()
    for fd in (s1, s2):
        tty.setraw(fd)
    done = threading.Event()

    def relay() -> None:
        while not done.is_set():
            r, _, _ = select.select([m1, m2], [], [], 0.05)
            for src in r:
                try:
                    os.write(m2 if src == m1 else m1, os.read(src, 65536))
                except OSError:  # the other side's device is closed for now (EIO): wait for it
                    time.sleep(0.005)

    t = threading.Thread(target=relay, daemon=True)
    t.start()
    try:
        yield os.ttyname(s1), os.ttyname(s2)
    finally:
        done.set()
        t.join(timeout=1)
        for fd in (m1, s1, m2, s2):
            with contextlib.suppress(OSError):
                os.close(fd)


# What `companion run` logs once its autopilot link is open and its loop runs (companion/onboard/daemon.py).
SERVICE_READY_LINE = "per-sample kernel:"


def wait_for_line(path: Path, needle: str, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Block until the log ``path`` (written by ``proc``) holds ``needle``: a process's own word that it is ready,
    instead of a guess at how long its start-up takes on a loaded machine. Raises if ``proc`` exits first or
    ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if needle in path.read_text(errors="replace"):
                return
        except FileNotFoundError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[0]} exited ({proc.returncode}) before logging {needle!r}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path} holds no {needle!r} after {timeout_s:.0f} s")
        time.sleep(0.05)
