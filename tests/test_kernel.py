"""The compiled per-sample kernel (companion.nav.kernel) equals the Python step to the last bit: on the step's
branches, on simulated flights through the whole navigator (vision included), and on the real logs replayed."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.nav import kernel, strapdown
from companion.nav.config import FilterConfig
from companion.nav.navigator import Navigator
from companion.nav.rotation import quat_to_dcm
from companion.onboard.config import load_config
from companion.record.replay import Replayer
from sitl.scenarios import make_scenario, simulate
from tests.conftest import shared_data

REPO = Path(__file__).resolve().parents[1]

needs_numba = pytest.mark.skipif(strapdown.STEP is strapdown.step_floats, reason=f"no compiled kernel: {kernel.STATUS}")


def _bits(x) -> bytes:
    return np.asarray(x, dtype=np.float64).tobytes()


def _state_bits(filt) -> bytes:
    n = filt.nav
    return _bits([n.time_s, n.lat_rad, n.lon_rad, n.alt_m, *n.vel_n_mps, *n.C_b_n.ravel(), *n.bias_gyro_rps,
                  *n.bias_accel_mps2]) + _bits(filt.P)  # fmt: skip


@needs_numba
def test_the_kernel_is_compiled_here() -> None:
    """numba is a dependency: on this machine the compiled kernel must be in use, not the fallback."""
    assert kernel.STATUS.startswith("numba"), kernel.STATUS


@needs_numba
def test_compiled_step_equals_python_step_on_random_samples(rng: np.random.Generator) -> None:
    """Every branch (rates or increments, with and without history), wide ranges of every input, bit for bit."""
    base = list(kernel.check_args())
    for k in range(3000):
        a = list(base)
        a[0] = float(rng.uniform(1e-4, 0.1))
        a[1] = bool(k % 2)
        a[2], a[3], a[4], a[5], a[7], a[8], a[10], a[14] = (
            tuple(rng.normal(0, s, 3).tolist()) for s in (0.05, 0.2, 1e-3, 0.1, 0.05, 0.2, 30.0, 30.0)
        )
        a[6], a[9] = bool(k % 3), bool(k % 5)
        a[11], a[12], a[13] = float(rng.uniform(-1.5, 1.5)), float(rng.uniform(-3.1, 3.1)), float(rng.normal(0, 2e3))
        q = rng.normal(size=4)
        a[15] = tuple(map(tuple, quat_to_dcm(q / np.linalg.norm(q)).tolist()))
        a[16] = tuple(rng.normal(0, 1, 7).tolist())
        args = tuple(a)
        assert strapdown.STEP(*args) == strapdown.step_floats(*args), args


def _navigators_on(sim, cfg: FilterConfig, monkeypatch) -> tuple[Navigator, Navigator]:
    out = []
    for step in (strapdown.STEP, strapdown.step_floats):
        monkeypatch.setattr(strapdown, "STEP", step)  # Strapdown() takes the module's STEP
        nav = Navigator(cfg)
        for _, kind, x in sim.events():
            if kind == sim.IMU:
                nav.imu(x)
            elif kind == sim.GPS:
                nav.gps(x)
            else:
                nav.frame(x)
        out.append(nav)
    return out[0], out[1]


@needs_numba
@pytest.mark.parametrize("scenario, camera", [("paper", True), ("paper", False)])
def test_navigator_bit_equal_on_simulated_flights(scenario: str, camera: bool, monkeypatch) -> None:
    sim = simulate(make_scenario(scenario, duration_s=30.0), 3, camera=camera)
    cfg = load_config(None).filter
    fast, slow = _navigators_on(sim, cfg, monkeypatch)
    assert fast.filter is not None and slow.filter is not None
    assert _state_bits(fast.filter) == _state_bits(slow.filter)
    assert fast.counters == slow.counters


def _replay(log: Path, step, monkeypatch) -> tuple[bytes, list]:
    monkeypatch.setattr(strapdown, "STEP", step)
    res = Replayer(load_config(None), allow_slow_imu=True, progress=False).run(log)
    ests = [(t, _bits([e.lat_rad, e.lon_rad, e.alt_m, *e.vel_n_mps, *e.euler_rad, *e.sd_euler_rad]))
            for t, e in res.estimates]  # fmt: skip
    return _state_bits(res.service.nav.filter), ests


@needs_numba
@pytest.mark.parametrize("name", ["arducopter_real_log171.bin", "sitl_vtol.tlog"])
def test_replay_bit_equal_on_the_real_logs(name: str, monkeypatch) -> None:
    log = shared_data("mavlink", name)
    fast = _replay(log, strapdown.STEP, monkeypatch)
    slow = _replay(log, strapdown.step_floats, monkeypatch)
    assert len(fast[1]) > 100
    assert fast == slow


def test_without_numba_the_python_step_is_used() -> None:
    """numba not importable (a blocked import here): the Python step, and the reason in kernel.STATUS."""
    probe = ("import sys; sys.modules['numba'] = None\n"
             "from companion.nav import kernel, strapdown\n"
             "assert strapdown.STEP is strapdown.step_floats\n"
             "print(kernel.STATUS)\n")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("python: numba not importable")


def test_a_compiler_failure_falls_back_to_python(monkeypatch) -> None:
    """A kernel the compiler refuses (here: one it cannot type) gives the Python function back, not a crash."""
    monkeypatch.setattr(kernel, "STATUS", kernel.STATUS)  # restored after the test: other tests read it

    def untypable_step(*args):
        return object()

    step = kernel.compile_step(untypable_step, strapdown._rotate, strapdown._exp_coeffs, strapdown.earth)
    assert step is untypable_step
    assert kernel.STATUS.startswith("python: numba failed"), kernel.STATUS


@needs_numba
def test_the_command_line_caches_the_kernel_under_the_state_directory(tmp_path: Path) -> None:
    """`companion replay` (as `companion run`) puts numba's cache under the state directory: the first start
    compiles and writes it, the second loads it (the index files are not rewritten)."""
    log = shared_data("mavlink", "sitl_vtol.tlog")
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "STATE_DIRECTORY", "NUMBA_DISABLE_JIT")}
    env |= {"XDG_DATA_HOME": str(tmp_path), "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "companion.cli", "replay", str(log), "--quiet", "--allow-slow-imu"]
    cache = tmp_path / "companion" / "numba-cache"
    subprocess.run(cmd, env=env, cwd=REPO, check=True, capture_output=True, timeout=300)
    first = {p: p.stat().st_mtime_ns for p in cache.rglob("*.nbi")}
    assert any("step_floats" in p.name for p in first), sorted(cache.rglob("*"))
    subprocess.run(cmd, env=env, cwd=REPO, check=True, capture_output=True, timeout=300)
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*.nbi")} == first


@needs_numba
def test_a_stale_cached_kernel_is_compiled_afresh(tmp_path: Path) -> None:
    """numba checks only a kernel's own file: an Earth constant changed in earth.py (here: patched before the
    import) leaves the cached strapdown kernel stale. The start-up check sees it and recompiles, not Python."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "PYTHONPATH": str(REPO)}
    env.pop("NUMBA_DISABLE_JIT", None)
    first = "from companion.nav import kernel, strapdown; print(kernel.STATUS)"
    patched = ("import companion.nav.earth as e; e.OMEGA_IE_RPS *= 1.0 + 1e-9\n"
               "from companion.nav import kernel, strapdown\n"
               "assert strapdown.STEP is not strapdown.step_floats, kernel.STATUS\n"
               "args = kernel.check_args()\n"
               "assert strapdown.STEP(*args) == strapdown.step_floats(*args)\n"
               "print(kernel.STATUS)")  # fmt: skip
    outs = []
    for code in (first, patched, patched):
        r = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True,
                           timeout=300)  # fmt: skip
        assert r.returncode == 0, r.stderr[-2000:]
        outs.append(r.stdout.strip())
    assert outs[0] == f"numba {numba_version()}"
    assert outs[1].endswith("(its cache was stale: recompiled)"), outs
    assert outs[2] == outs[0]  # the fresh kernel went into the cache


def numba_version() -> str:
    import numba

    return numba.__version__
