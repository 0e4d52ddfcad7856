"""Helpers for end-to-end tests: free ports, processes that are always stopped, a pty pair relay."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

from sitl.procs import SERVICE_READY_LINE, free_port, process, pty_pair, wait_for_line  # noqa: F401  (imported from here)

BIN = Path(sys.executable).parent


def sitl_cmd(*args: str) -> list[str]:
    """The companion-sitl command (the console script, or the module when the script is not installed)."""
    exe = BIN / "companion-sitl"
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "sitl.cli", *args]


def wait_until(cond: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll ``cond`` until it holds or ``timeout_s`` of host time passed; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(poll_s)
    return cond()
