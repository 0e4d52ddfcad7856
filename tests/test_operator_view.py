"""What an operator looks at: `companion --version`, progress output only on a terminal, the per-run report page,
self-explaining figures, and the decoded MAVLink channels of a recording with the Foxglove layout that shows them."""

from __future__ import annotations

import subprocess
import tomllib
from pathlib import Path

from .conftest import shared_data
from .e2e_util import BIN

ROOT = Path(__file__).resolve().parents[1]


def test_version_prints_the_package_version() -> None:
    want = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    r = subprocess.run([str(BIN / "companion"), "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"companion {want}", (r.stdout, r.stderr)


def test_no_progress_bar_into_a_pipe() -> None:
    """stderr is a pipe here: the replay's lines come out with no carriage-return progress updates before them."""
    path = shared_data("mavlink", "sitl_vtol.tlog")
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--allow-slow-imu"], capture_output=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert b"\r" not in r.stderr and b"it/s" not in r.stderr, r.stderr[:300]


def test_experiment_progress_only_on_a_terminal(tmp_path: Path, monkeypatch, capsys) -> None:
    """The Monte Carlo bar of `experiment --runs N` is not drawn into a file or pipe either."""
    import sys

    from companion import experiment

    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    monkeypatch.setattr(experiment, "run_once", _tiny_run(experiment))
    experiment.run_experiment(tmp_path, vision=False, seed=0, runs=2)
    assert "monte carlo" not in capsys.readouterr().err


def _tiny_run(experiment):
    real = experiment.run_once
    cache: dict = {}

    def run(seed, vision, paper_case=False):
        if "r" not in cache:
            cache["r"] = real(seed, vision, paper_case=paper_case)
        return cache["r"]

    return run
