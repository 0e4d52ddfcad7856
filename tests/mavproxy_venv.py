"""MAVProxy in its own virtual environment, ``.venv-mavproxy`` beside the project's (MAVProxy pins the GUI OpenCV
build, which must not enter the project's ``.venv``). Created on first use, under a lock file so that the
``make test`` warm-up (started by ``--prewarm-mavproxy`` while the other tests run) and the test that needs it never
install it twice at once."""

from __future__ import annotations

import fcntl
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VENV = REPO / ".venv-mavproxy"


def ensure() -> tuple[Path | None, str]:
    """The ``mavproxy.py`` executable, installing it if needed; (None, why) when it cannot be installed."""
    exe = VENV / "bin" / "mavproxy.py"
    with open(REPO / ".venv-mavproxy.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if exe.exists():
            return exe, ""
        py = VENV / "bin" / "python"
        if not py.exists():
            r = subprocess.run([sys.executable, "-m", "venv", str(VENV)], capture_output=True, text=True)
            if r.returncode != 0:
                return None, f"cannot create {VENV}: {r.stderr.strip().splitlines()[-1:]}"
        r = subprocess.run([str(py), "-m", "pip", "install", "--disable-pip-version-check", "-q", "MAVProxy"],
                           capture_output=True, text=True, timeout=1200)  # fmt: skip
        if r.returncode != 0 or not exe.exists():
            why = ((r.stderr or r.stdout).strip().splitlines() or [f"exit status {r.returncode}"])[-1]
            return None, f"MAVProxy cannot be installed into {VENV}: {why}"
        return exe, ""
