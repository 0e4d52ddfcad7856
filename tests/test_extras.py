"""The flight computer installs no ``[tools]`` extra: the commands that need it say so in one line (exit 2), and
the rest work without it. Its absence is simulated in a fresh interpreter (``sys.modules[name] = None`` makes
every import of it fail, as on a machine without it)."""

from __future__ import annotations

import os
import re
import struct
import subprocess
import sys
import tomllib
from pathlib import Path

from .conftest import shared_data

REPO = Path(__file__).resolve().parents[1]
TOOLS = ("matplotlib", "tqdm", "mcap", "pyins")
HINT = "pip install companion[tools]"


def _without_tools(*argv: str, blocked: tuple[str, ...] = TOOLS) -> subprocess.CompletedProcess[str]:
    code = (
        "import sys\n"
        f"for m in {blocked!r}: sys.modules[m] = None\n"
        "from companion.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, env=env, cwd=REPO,
                          timeout=300)  # fmt: skip


def _one_line_hint(r: subprocess.CompletedProcess[str], what: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"companion: error: {what}") and HINT in lines[0], lines[0]


def test_replay_of_an_mcap_recording_asks_for_the_tools_extra(tmp_path: Path) -> None:
    rec = tmp_path / "r.mcap"
    rec.write_bytes(b"\x89MCAP0\r\n" + bytes(64))
    _one_line_hint(_without_tools("replay", str(rec)), "reading an MCAP recording needs mcap")
    tlog = tmp_path / "f.tlog"
    tlog.write_bytes(struct.pack(">Q", 0) + b"\xfd" * 20)
    _one_line_hint(_without_tools("replay", str(tlog), "--tracks", str(rec)), "reading an MCAP recording needs mcap")


def test_replay_plots_ask_for_the_tools_extra(tmp_path: Path) -> None:
    tlog = tmp_path / "f.tlog"
    tlog.write_bytes(struct.pack(">Q", 0) + b"\xfd" * 20)
    _one_line_hint(_without_tools("replay", str(tlog), "--plot", str(tmp_path / "p")), "--plot needs matplotlib")
    assert not (tmp_path / "p").exists()


def test_replay_of_a_tlog_works_without_the_tools_extra() -> None:
    """The progress bar (tqdm) is asked for, and left out: the replay itself is the same."""
    path = shared_data("mavlink", "sitl_vtol.tlog")
    r = _without_tools("replay", str(path), "--allow-slow-imu")
    assert r.returncode == 0, r.stderr
    assert "IMU 795 samples (3.8 Hz), GPS 799 messages (3.8 Hz; 799 fixes to the filter)" in r.stdout


def test_recover_and_analysis_commands_ask_for_the_tools_extra(tmp_path: Path) -> None:
    rec = tmp_path / "r.mcap"
    rec.write_bytes(b"\x89MCAP0\r\n" + bytes(64))
    _one_line_hint(_without_tools("recover", str(rec)), "companion recover needs mcap")
    _one_line_hint(_without_tools("experiment", "paper", "--out", str(tmp_path / "x")),
                   "companion experiment needs matplotlib")  # fmt: skip
    assert not (tmp_path / "x").exists()
    _one_line_hint(_without_tools("validate", "rtk", "--out", str(tmp_path / "v")),
                   "companion validate rtk needs matplotlib")  # fmt: skip


def _names(reqs: list[str]) -> set[str]:
    return {re.match(r"[A-Za-z0-9_.\-]+", r).group(0).lower() for r in reqs}


def test_the_base_install_holds_no_tools() -> None:
    """`pip install .` is the flight computer's: the analysis packages are extras; `[test]` includes `[tools]`."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    base, extras = _names(project["dependencies"]), project["optional-dependencies"]
    assert base.isdisjoint({"matplotlib", "tqdm", "mcap", "python-ins", "pytest", "hypothesis", "atheris"}), base
    assert {"matplotlib", "tqdm", "mcap", "python-ins"} <= _names(extras["tools"])
    assert "companion[tools]" in extras["test"]
    # what the onboard modules import from outside the standard library is in the base install
    assert {"numpy", "scipy", "filterpy", "pymap3d", "pymavlink", "pyserial", "opencv-python-headless",
            "eclipse-zenoh", "protobuf", "foxglove-sdk"} <= base  # fmt: skip
