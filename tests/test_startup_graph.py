"""What `companion replay` and `companion run` have loaded when their loops start: the import graph, not the time.

Each check runs a fresh interpreter and reads ``sys.modules`` at a point of the command's own run: the replay at its
first Kalman update (every IMU sample before it integrated, the navigator initialised: the loop is running), and
at the end of the replay; `companion run` when its navigation core has loaded (before its loop). filterpy's
package import loads ``scipy.stats`` (``filterpy.stats``), so the Kalman filter is imported at the first update
(:mod:`companion.nav.covariance`), and `companion run` loads it on its core thread, before the loop. Whatever
numba loads of scipy for its own BLAS check (``scipy.linalg``) is numba's and is not asserted on.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import shared_data

REPO = Path(__file__).resolve().parents[1]

# Loaded by no command before it needs them: scipy's statistics (filterpy's import), pymavlink's links and their two
# extra dialects (a replay opens no link), protobuf (a tlog has no tracks), MCAP, plotting, progress bars, Dask, the
# camera's OpenCV, ULog, pandas, Zenoh, Foxglove.
HEAVY = ("filterpy", "scipy.stats", "scipy.ndimage", "scipy.optimize", "pymavlink.mavutil", "pymavlink.dialects.v10",
         "pymavlink.dialects.v20.all", "google.protobuf", "mcap", "matplotlib", "tqdm", "dask", "distributed", "cv2",
         "pyulog", "pandas", "zenoh", "foxglove")  # fmt: skip
FILTERPY = ("filterpy", "scipy.stats", "scipy.ndimage", "scipy.optimize")  # filterpy's import, with what it loads

# The replay of LOG in-process; ``seen`` gets sys.modules at the first Kalman update and at the end.
_REPLAY = r"""
import contextlib, io, json, sys
import companion.nav.covariance as cov
seen = {}
real = cov.Covariance.update
def first_update(self, y, H, R):
    seen.setdefault("first_update", sorted(sys.modules))
    return real(self, y, H, R)
cov.Covariance.update = first_update
import companion.cli
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    rc = companion.cli.main(["replay", sys.argv[1], "--quiet", "--allow-slow-imu"])
seen["end"] = sorted(sys.modules)
print(json.dumps({"rc": rc, **seen}))
"""


def _python(code: str, *args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=REPO, env=env,
                         timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def heavy_in(modules: list[str], heavy: tuple[str, ...] = HEAVY) -> list[str]:
    """The ``heavy`` packages (or modules) with anything of theirs in ``modules``."""
    return sorted({h for h in heavy for m in modules if m == h or m.startswith(h + ".")})


def test_heavy_in_sees_packages_and_their_modules() -> None:
    mods = ["numpy", "scipy", "scipy.linalg", "scipy.stats._stats_py", "filterpy.kalman", "pymavlink.mavutil"]
    assert heavy_in(mods) == ["filterpy", "pymavlink.mavutil", "scipy.stats"]
    assert heavy_in(["scipy", "scipy.linalg", "scipy.statsmodels_like", "pymavlink.dialects.v20.ardupilotmega"]) == []


def test_replay_of_a_tlog_runs_its_loop_without_the_heavy_modules() -> None:
    """The real ArduPlane telemetry log: in the loop at the first update nothing of HEAVY is loaded; at the end only
    filterpy and the scipy it loads, the first update's (no link, no protobuf, no MCAP, no plotting)."""
    out = _python(_REPLAY, str(shared_data("mavlink", "sitl_vtol.tlog")))
    assert out["rc"] == 0 and "first_update" in out, out.get("rc")  # the replay ran and reached an update
    at = out["first_update"]
    assert "companion.record.replay" in at and "companion.nav.kernel" in at  # the probe saw the replay's loop
    assert heavy_in(at) == []
    assert heavy_in(out["end"], tuple(h for h in HEAVY if h not in FILTERPY)) == []
    assert "filterpy" in heavy_in(out["end"])


def test_the_first_update_loads_filterpy_and_is_the_kalman_update() -> None:
    """Covariance imports filterpy at its first update (not before), and each update, the first and the next on the
    same engine, is the Kalman update in Joseph form: K = P Hᵀ S⁻¹, δx = K y, P⁺ = (I − KH) P (I − KH)ᵀ + K R Kᵀ."""
    code = r"""
import json, sys
import numpy as np
from companion.nav.covariance import Covariance
rng = np.random.default_rng(3)
A = rng.normal(size=(21, 21))
P = A @ A.T + np.eye(21)
H, R = rng.normal(size=(2, 21)), np.diag([0.5, 0.7])
cov = Covariance(P)
before = "filterpy" in sys.modules
ok = []
for y in (rng.normal(size=2), rng.normal(size=2)):
    dx = cov.update(y, H, R)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    IKH = np.eye(21) - K @ H
    P = IKH @ P @ IKH.T + K @ R @ K.T
    ok.append(bool(np.allclose(dx, K @ y, rtol=1e-10, atol=0) and np.allclose(cov.P, P, rtol=1e-10, atol=1e-12)))
print(json.dumps({"before": before, "after": "filterpy.kalman.kalman_filter" in sys.modules, "ok": ok}))
"""
    out = _python(code)
    assert out["before"] is False and out["after"] is True
    assert out["ok"] == [True, True]


def test_companion_run_loads_the_deferred_modules_on_its_core_thread() -> None:
    """What the core imports only at first use is loaded before `companion run`'s loop (companion/onboard/early.py),
    so the first GPS fix and the first camera frame in flight wait for no import; the recorder only when recording."""
    code = r"""
import json, sys
from companion.onboard.config import load_config
from companion.onboard.early import CoreLoader, core_modules
cfg = load_config(None)
cfg.recording.enabled = False
loader = CoreLoader(core_modules(cfg))
loader.start()
loader.join()
print(json.dumps({"error": repr(loader.error), "modules": sorted(sys.modules)}))
"""
    out = _python(code)
    assert out["error"] == "None", out["error"]
    mods = set(out["modules"])
    assert {"companion.onboard.daemon", "filterpy.kalman"} <= mods
    assert "companion.proto.tracks_pb2" in mods  # zenoh is on by default: camera tracks are expected
    assert "companion.onboard.recording" not in mods and heavy_in(out["modules"], ("mcap", "matplotlib")) == []
