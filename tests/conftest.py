"""Shared fixtures and helpers for the test-suite."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

from companion.analysis.data import paths
from companion.nav.rotation import euler_to_dcm
from companion.nav.types import NavState


def random_state(rng: np.random.Generator, pitch_deg: float | None = None, speed: float | None = None) -> NavState:
    """A random but plausible navigation state."""
    lat = math.radians(rng.uniform(-70, 70))
    lon = math.radians(rng.uniform(-180, 180))
    alt = rng.uniform(-100, 3000)
    v = rng.normal(0, 15, 3) if speed is None else speed * np.array([1.0, 0.3, -0.1]) / 1.0484
    pitch = math.radians(rng.uniform(-60, 60) if pitch_deg is None else pitch_deg)
    C = euler_to_dcm(rng.uniform(-math.pi, math.pi), pitch, rng.uniform(-math.pi, math.pi))
    return NavState(0.0, lat, lon, alt, v, C, rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3))


# ---- the state directory -------------------------------------------------------------------------------------
# Parameters and recordings default to $STATE_DIRECTORY, else $XDG_DATA_HOME/companion (onboard/config.py): set here,
# at import, before any fixture of any scope starts a process (children inherit it), so that a test that gives no
# state_directory writes into a throw-away folder of this run, never into the user's home or a real state folder.
_XDG_DATA_HOME = tempfile.mkdtemp(prefix="companion-test-data-")
os.environ["XDG_DATA_HOME"] = _XDG_DATA_HOME
os.environ.pop("STATE_DIRECTORY", None)


def pytest_unconfigure(config: pytest.Config) -> None:
    shutil.rmtree(_XDG_DATA_HOME, ignore_errors=True)


# ---- the live group ---------------------------------------------------------------------------------------------
# Tests that start processes running in real time are marked ``live``. Under xdist (``make test`` runs
# ``-n 2 --dist loadgroup``) they all go to one group, so that one worker runs them one after another while the other
# worker runs the in-process tests: two live flights never share the two cores. A test that starts a process in its
# own session (sitl.procs.process, the helper every live test uses) without the mark fails at once, so a new live
# test cannot slip into the parallel part.
_current: list[pytest.Item | None] = [None]
_popen_init = subprocess.Popen.__init__


def _guarded_popen_init(self, args, *a, **kw):  # type: ignore[no-untyped-def]
    item = _current[0]
    if kw.get("start_new_session") and item is not None and item.get_closest_marker("live") is None:
        cmd = args[0] if isinstance(args, list | tuple) else args
        raise RuntimeError(f"{item.nodeid} starts a live process ({cmd}): mark it @pytest.mark.live")
    _popen_init(self, args, *a, **kw)


subprocess.Popen.__init__ = _guarded_popen_init  # type: ignore[method-assign]


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--prewarm-mavproxy", action="store_true",
                     help="install MAVProxy's own venv in the background while the tests run (make test)")  # fmt: skip


def pytest_configure(config: pytest.Config) -> None:
    if config.getoption("--prewarm-mavproxy") and not hasattr(config, "workerinput"):
        from . import mavproxy_venv

        threading.Thread(target=mavproxy_venv.ensure, name="mavproxy-venv", daemon=True).start()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("live") is not None:
            item.add_marker(pytest.mark.xdist_group("live"))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):  # type: ignore[no-untyped-def]
    _current[0] = item  # fixtures set up for this item (module-scoped ones too) run under its mark
    try:
        yield
    finally:
        _current[0] = None


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def shared_data(*parts: str) -> Path:
    """A file or folder of the real recordings, found as the commands find it (``companion.analysis.data.paths``:
    COMPANION_DATA, ../shared/data, the ``make data`` cache); the test is skipped, saying where it looked, if absent.
    Every test that reads real data goes through here."""
    try:
        return paths.require(*parts)
    except paths.DataNotFoundError as e:
        pytest.skip(f"real data not available: {e}")


def random_error(rng: np.random.Generator, clone: bool = False) -> np.ndarray:
    """A plausible error-state vector (15 core states, plus the 6 clone states when ``clone``)."""
    core = [
        rng.normal(0, 5, 3),
        rng.normal(0, 0.5, 3),
        rng.normal(0, 0.02, 3),
        rng.normal(0, 1e-3, 3),
        rng.normal(0, 0.05, 3),
    ]
    extra = [rng.normal(0, 5, 3), rng.normal(0, 0.02, 3)] if clone else []
    return np.concatenate(core + extra)
