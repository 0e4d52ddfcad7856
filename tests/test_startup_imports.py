"""Start-up: the modules a fresh interpreter loads for `companion run` and `companion replay`, and who imports them.

The graph is measured, not the time: each path runs in a new interpreter whose ``builtins.__import__`` records every
import statement (the importing module and the target, cached or not), and then lists ``sys.modules``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import shared_data

REPO = Path(__file__).resolve().parents[1]

# Recorded imports: (the importing module's __name__, the target's absolute name).
_PROBE = r"""
import builtins, importlib.util, json, sys
edges = set()
_real = builtins.__import__
def _hook(name, globals=None, locals=None, fromlist=(), level=0):
    g = globals or {}
    target = importlib.util.resolve_name("." * level + name, g.get("__package__")) if level else name
    if g.get("__name__") not in (None, "importlib._bootstrap"):  # the machinery (fromlist, C calls): not a statement
        edges.add((g["__name__"], target))
    return _real(name, globals, locals, fromlist, level)
builtins.__import__ = _hook
try:
    exec(compile(sys.argv[1], "<path>", "exec"), {"__name__": "__main__"})
finally:
    builtins.__import__ = _real
    print(json.dumps({"modules": sorted(sys.modules), "edges": sorted(edges)}))
"""

RUN_PATH = (
    # what `companion run` imports before its event loop starts (cli._run), without opening a link
    "import companion.cli\n"
    "from companion.onboard.config import load_config, validate\n"
    "from companion.onboard.logsetup import setup_logging\n"
    "from companion.onboard.daemon import run_service\n"
    "validate(load_config(None))\n"
)


def replay_path(log: Path) -> str:
    """``companion replay LOG`` itself, in-process."""
    return (
        "import companion.cli, contextlib, io\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    rc = companion.cli.main(['replay', {str(log)!r}, '--quiet', '--allow-slow-imu'])\n"
        "assert rc == 0, rc\n"
    )

# Packages neither path uses: plotting, progress bars, MCAP reading, ULog, the peer filter, pandas, the camera's OpenCV,
# the simulator, the test tools.
NEVER = frozenset({"matplotlib", "tqdm", "mcap", "pyulog", "pyins", "pandas", "cv2", "sitl", "pytest", "hypothesis",
                   "distributed", "dask"})  # fmt: skip


def import_graph(code: str) -> tuple[set[str], set[tuple[str, str]]]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = subprocess.run([sys.executable, "-c", _PROBE, code], capture_output=True, text=True, cwd=REPO, env=env,
                         timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    return set(out["modules"]), {tuple(e) for e in out["edges"]}


def scipy_importers(edges: set[tuple[str, str]]) -> set[str]:
    """The modules outside scipy that import any part of it."""
    return {a for a, b in edges if b.split(".")[0] == "scipy" and a.split(".")[0] != "scipy"}


def _check(modules: set[str], edges: set[tuple[str, str]]) -> None:
    assert sorted({m.split(".")[0] for m in modules} & NEVER) == []
    # None of our modules imports scipy: numba's CPU target loads scipy.linalg (its BLAS check), and filterpy, imported
    # at the first Kalman update, scipy.stats (filterpy/__init__ imports filterpy.stats; docs/benchmarks.md).
    importers = scipy_importers(edges)
    assert {m for m in importers if m.split(".")[0] == "companion"} == set(), importers


def test_the_run_path_imports_no_scipy_of_its_own_and_no_tools() -> None:
    modules, edges = import_graph(RUN_PATH)
    assert "companion.onboard.service" in modules and "companion.nav.filter" in modules  # the probe saw the path
    _check(modules, edges)
    assert "companion.record.replay" not in modules and "foxglove" not in modules  # recorder: when recording only


def until_first_heartbeat(port: int) -> str:
    """``companion run`` itself, in-process, stopped when it sends its first HEARTBEAT (the link is open and the
    autopilot awaited): what is loaded then is what waiting for the autopilot costs."""
    return (
        "import os, companion.onboard.early as early\n"
        "def first(self, now):\n"
        "    import json, sys\n"
        "    print(json.dumps({'modules': sorted(sys.modules), 'edges': []}), flush=True)\n"
        "    os._exit(0)\n"
        "early.EarlyLink.heartbeat = first\n"
        "import companion.cli\n"
        f"companion.cli.main(['run', '--link', 'udpin:127.0.0.1:{port}', '--no-zenoh', '--no-record'])\n"
    )


def test_companion_run_waits_for_the_autopilot_before_the_navigation_core_loads() -> None:
    """The first HEARTBEAT goes out with the link, the configuration, the ground station and pymavlink loaded: not
    the service, the navigator, the filter, filterpy, scipy, numba or the recorder (they load on a thread
    meanwhile: companion/onboard/early.py)."""
    from tests.e2e_util import free_port

    modules, _ = import_graph(until_first_heartbeat(free_port()))
    assert "companion.onboard.early" in modules and "pymavlink.mavutil" in modules  # the probe saw the path
    heavy = {"companion.onboard.service", "companion.nav.navigator", "companion.nav.filter", "companion.nav.kernel",
             "companion.onboard.recording"}  # fmt: skip
    assert sorted(heavy & modules) == []
    assert sorted({m.split(".")[0] for m in modules} & {"filterpy", "scipy", "numba", "foxglove", "zenoh"}) == []


def test_the_replay_path_of_a_tlog_imports_no_scipy_of_its_own_and_no_tools() -> None:
    modules, edges = import_graph(replay_path(shared_data("mavlink", "sitl_vtol.tlog")))
    assert "companion.record.replay" in modules and "companion.nav.filter" in modules
    _check(modules, edges)
    assert "foxglove" not in modules  # no --out: nothing is recorded


def test_the_probe_sees_who_imports_scipy() -> None:
    """The hook attributes an import to the module whose statement it is, cached or not."""
    _, edges = import_graph("import scipy.special\nimport json\nfrom scipy import special\n")
    assert scipy_importers(edges) == {"__main__"}
