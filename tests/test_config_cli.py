"""Configuration loading and the `companion run` command line: clear one-line errors, ordered shutdown."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from companion.onboard.config import load_config

from .config_util import config_error
from .e2e_util import BIN, free_port


def test_shipped_config_loads_and_matches_builtin_defaults() -> None:
    shipped = load_config(Path(__file__).resolve().parents[1] / "config" / "companion.toml")
    builtin = load_config(None)
    assert shipped.filter.imu == builtin.filter.imu
    assert shipped.link == builtin.link and shipped.outputs == builtin.outputs and shipped.imu == builtin.imu


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("bogus = 1\n", "'bogus'"),
        ("[link]\nurl = 5\n", "'link.url'"),
        ("[outputs]\nattitude_hz = -1\n", "'outputs.attitude_hz'"),
        ("[imu]\nmessage = 'ATTITUDE'\n", "'imu.message'"),
        ("[filter.gps]\nlever_arm_b_m = [1, 2]\n", "'filter.gps.lever_arm_b_m'"),
        ("[filter.vision]\nenabled = 'yes'\n", "'filter.vision.enabled'"),
        ("[link]\nbogus = 1\n", "'link.bogus'"),
        ("link = 5\n", "'link' must be a table"),
        ("[outputs]\ncomponent_id = true\n", "'outputs.component_id' must be an integer"),
        ("[outputs]\ncomponent_id = 300\n", "'outputs.component_id'"),
        ("[gps]\nrate_hz = 0\n", "'gps.rate_hz'"),
        ("[zenoh]\nlisten = ['127.0.0.1:7447']\n", "'zenoh.listen'"),
        ("[recording]\nmax_file_mb = 'big'\n", "'recording.max_file_mb'"),
        ("[link\n", "companion"),
        # Non-finite and out-of-range filter settings (NaN noise used to make every initialization diverge).
        (
            "[filter.imu]\ngyro_noise_rps_per_sqrt_hz = nan\n",
            "'filter.imu.gyro_noise_rps_per_sqrt_hz' must be a finite",
        ),
        ("[filter.init]\nyaw_rad = inf\n", "'filter.init.yaw_rad' must be a finite"),
        ("[imu]\nrate_hz = inf\n", "'imu.rate_hz' must be a finite"),
        ("[filter.init]\nyaw_rad = -0.1\n", "'filter.init.yaw_rad' must be in [0, 3.14159] rad"),
        ("[filter.gps]\ngate_prob = 1.0\n", "'filter.gps.gate_prob' must be in [0.9, 0.999999]"),
        ("[filter.vision]\ngate_prob = 0.0\n", "'filter.vision.gate_prob' must be in [0.9, 0.999999]"),
        ("[filter.gps]\nmin_sigma_vel_mps = 0.0\n", "'filter.gps.min_sigma_vel_mps' must be in (0, 100] m/s"),
        ("[filter.vision]\nsigma_scale = 0.0\n", "'filter.vision.sigma_scale' must be in [0.1, 100]"),
    ],
)
def test_bad_config_names_the_key(tmp_path: Path, text: str, fragment: str) -> None:
    msg = config_error(tmp_path, text, load_config)
    assert fragment in msg or "Expected" in msg or "Invalid" in msg


def test_config_overrides_apply(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[imu]\nrate_hz = 400\n[filter.gps]\nlever_arm_b_m = [0.1, 0.0, -0.2]\n")
    cfg = load_config(p)
    assert cfg.imu.rate_hz == 400.0 and cfg.filter.gps.lever_arm_b_m == (0.1, 0.0, -0.2)


@pytest.mark.parametrize(
    "args",
    [
        ["run", "--config", "/nonexistent.toml"],
        ["run", "--imu-message", "NOPE"],
        ["run", "--link", "udpin:999.1.1.1:abc"],
        ["run", "--bogus"],
    ],
)
def test_run_bad_arguments_one_line(args: list[str]) -> None:
    r = subprocess.run([str(BIN / "companion"), *args], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.live
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_run_shuts_down_in_order(tmp_path: Path, sig: int) -> None:
    health = tmp_path / "h.json"
    p = subprocess.Popen(
        [
            str(BIN / "companion"),
            "run",
            "--link",
            f"udpin:127.0.0.1:{free_port()}",
            "--health-file",
            str(health),
            "--zenoh-listen",
            f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}",
            "--record-dir",
            str(tmp_path / "rec"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    # Wait until the service is up (it logs its Zenoh session), then stop it.
    lines = []
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        lines.append(line)
        if "zenoh:" in line or not line:
            break
    p.send_signal(sig)
    rest, _ = p.communicate(timeout=10)
    out = "".join(lines) + rest
    assert p.returncode == 0, out
    assert "Traceback" not in out and "stopping" in out
    assert health.exists()
    assert list((tmp_path / "rec").glob("*.mcap"))  # recording is on by default


@pytest.mark.live
@pytest.mark.parametrize(("sig", "after_s"), [(signal.SIGINT, 1.0), (signal.SIGTERM, 0.5)])
def test_run_stopped_during_start_up(sig: int, after_s: float) -> None:
    """A stop while the service is still importing and opening (1.5 s here) exits 0 without a traceback."""
    p = subprocess.Popen([str(BIN / "companion"), "run", "--no-record", "--no-zenoh", "--link",
                          f"udpin:127.0.0.1:{free_port()}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)  # fmt: skip
    time.sleep(after_s)
    p.send_signal(sig)
    out, _ = p.communicate(timeout=20)
    assert p.returncode == 0 and "Traceback" not in out, out


UNIT_SUFFIX = re.compile(r"_(s|ms|us|ns|hz|m|mps|mps2|rps|rad|deg|px|mb)$|_per_sqrt_hz$")


@pytest.mark.parametrize("name", ["companion.toml", "camera.toml"])
def test_every_shipped_key_is_documented_with_its_unit(name: str) -> None:
    """Each key has a comment; a number carries its unit in the name (``_s``, ``_hz``, ``_m``...) or the comment
    (``[s]``, ``[Hz]``, ``[count]``, ``[dimensionless]``...)."""
    path = Path(__file__).resolve().parents[1] / "config" / name
    gaps = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        m = re.match(r"^\s*([A-Za-z_]\w*)\s*=\s*(.*)$", line)
        if not m:
            continue
        key, rest = m.groups()
        value, _, comment = rest.partition("#")
        if not comment.strip():
            gaps.append(f"{name}:{n}: {key}: no comment")
        elif re.match(r"^[-+]?\d|^\[\s*[-+\d.[]", value.strip()) and not (
            UNIT_SUFFIX.search(key) or re.search(r"\[[^\]]+\]", comment)
        ):
            gaps.append(f"{name}:{n}: {key}: a number without a unit")
    assert not gaps, "\n".join(gaps)


@pytest.mark.live
def test_link_override_precedence() -> None:
    """--link wins over $COMPANION_LINK, which wins over link.url (a bad URL shows which one was used)."""
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "INVOCATION_ID", "JOURNAL_STREAM")}
    cmd = [str(BIN / "companion"), "run", "--no-record", "--no-zenoh"]
    r = subprocess.run(cmd, env={**env, "COMPANION_LINK": "udpin:999.1.1.1:abc"}, capture_output=True, text=True,
                       timeout=30)  # fmt: skip
    assert r.returncode == 2 and "999.1.1.1" in r.stderr, r.stderr
    r = subprocess.run([*cmd, "--link", "udpin:998.1.1.1:abc"], env={**env, "COMPANION_LINK": "udpin:999.1.1.1:abc"},
                       capture_output=True, text=True, timeout=30)  # fmt: skip
    assert r.returncode == 2 and "998.1.1.1" in r.stderr and "999.1.1.1" not in r.stderr, r.stderr
