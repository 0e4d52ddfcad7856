"""One schema (companion/onboard/config_schema.py) for every numeric setting: the TOML loader, the MAVLink parameter
protocol and params.json refuse the same values, with one line naming the key; a bad file stops `companion run`
with exit 2, a damaged params.json does not stop it."""

from __future__ import annotations

import json
import logging
import subprocess
from pathlib import Path

import numpy as np
import pytest

from companion.onboard.config import ConfigError, ServiceConfig, config_from_dict, leaves, load_config
from companion.onboard.config_schema import SCHEMA
from companion.onboard.params import PARAMS, load_persisted, normalize

from .config_util import config_error
from .e2e_util import BIN, free_port


def test_every_numeric_key_has_a_spec() -> None:
    """A new number without a declared range fails here, not in flight."""
    keys = [k for k, _ in leaves(ServiceConfig())]
    assert [k for k in keys if k not in SCHEMA] == []
    assert sorted(set(SCHEMA) - set(keys)) == []  # and no entry for a key that does not exist


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[recording]\nfoxglove_port = 70000\n", "recording.foxglove_port"),
        ("[imu]\nrate_hz = 1e-33\n", "imu.rate_hz"),
        ("[filter.vision]\nmin_inliers = 0\n", "filter.vision.min_inliers"),
        ("[filter.vision]\nmin_tracks = -3\n", "filter.vision.min_tracks"),
        ("[filter.vision]\nransac_iters = 0\n", "filter.vision.ransac_iters"),
        ("[imu]\ninstance = -1\n", "imu.instance"),
        ("[link]\nbaud = -9600\n", "link.baud"),
        ("[gcs]\nbaud = 1" + "0" * 400 + "\n", "gcs.baud"),
        ("[filter]\nmax_imu_gap_s = 0\n", "filter.max_imu_gap_s"),
        ("[filter]\nmax_imu_gap_s = 0.005\n", "filter.max_imu_gap_s"),  # shorter than one 100 Hz IMU period
        ("[filter.vision]\nC_b_c = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]\n", "filter.vision.C_b_c"),
        ("[filter.vision]\nC_b_c = [[nan, 0, 0], [0, 1, 0], [0, 0, 1]]\n", "filter.vision.C_b_c"),
        ("[filter.vision]\nC_b_c = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n", "filter.vision.C_b_c"),  # a reflection
        ("[filter.vision]\nlever_arm_b_m = [nan, 0, 0]\n", "filter.vision.lever_arm_b_m"),
        ("[filter.gps]\nlever_arm_b_m = [0, inf, 0]\n", "filter.gps.lever_arm_b_m"),
        ("[gps]\nrate_hz = 0.5\n", "gps.rate_hz"),  # below CMP_GPS_HZ's range: the loader and the protocol agree
        ("max_tracks = 0\n", "max_tracks"),
    ],
)
def test_bad_value_refused_naming_the_key(tmp_path: Path, text: str, key: str) -> None:
    msg = config_error(tmp_path, text, load_config)
    assert f"'{key}'" in msg and "\n" not in msg and len(msg) < 200, msg


def test_rotation_close_to_orthonormal_accepted() -> None:
    c = config_from_dict({"filter": {"vision": {"C_b_c": [[0, 1, 0], [0, 0, 1], [1, 0, 1e-9]]}}})
    assert np.linalg.det(c.filter.vision.C_b_c) == pytest.approx(1.0)


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_parameter_ranges_are_the_loader_ranges(p) -> None:
    """At each end of a parameter's range and just beyond it, the loader and PARAM_SET's check say the same."""
    *parents, leaf = p.path.split(".")
    lo, hi = p.spec.lo, p.spec.hi
    step = 1 if isinstance(lo, int) and isinstance(hi, int) else max(abs(hi), abs(lo), 1e-6) * 1e-3
    for value, ok in ((lo, True), (hi, True), (lo - step, False), (hi + step, False)):
        if isinstance(getattr(_sub(ServiceConfig(), parents), leaf), bool):
            if value not in (0, 1):
                continue
            value = bool(value)
        table: dict = {}
        t = table
        for part in parents:
            t = t.setdefault(part, {})
        t[leaf] = value
        try:
            config_from_dict(table)
            loaded = True
        except ConfigError:
            loaded = False
        assert loaded is ok, (p.name, value)
        assert (normalize(p, float(value)) is not None) is ok, (p.name, value)


def _sub(obj, parts):
    for part in parts:
        obj = getattr(obj, part)
    return obj


@pytest.mark.parametrize(
    "content",
    [
        '{"format": "companion-params/1", "params": {"CMP_GPS_HZ": 1' + "0" * 400 + "}}",
        '{"params": {"CMP_VIS_MININL": 0, "CMP_IMU_HZ": -1e400}}',
        "[" * 100_000,
        '{"params": {"CMP_ATT_HZ": [1, 2], "CMP_VIS_EN": "yes"}}',
    ],
    ids=["400_digits", "out_of_range", "deep", "wrong_types"],
)
def test_damaged_params_json_warns_and_keeps_the_configuration(tmp_path: Path, caplog, content: str) -> None:
    (tmp_path / "params.json").write_text(content)
    cfg = load_config(None)
    cfg.state_directory = str(tmp_path)
    before = json.dumps(cfg.__dict__, default=str)
    with caplog.at_level(logging.WARNING, logger="companion.onboard.params"):
        assert load_persisted(cfg) == {}
    assert json.dumps(cfg.__dict__, default=str) == before
    assert any("ignoring persisted" in r.getMessage() for r in caplog.records)


def test_params_json_refused_when_it_breaks_a_cross_check(tmp_path: Path, caplog) -> None:
    """CMP_IMU_HZ = 10 is in range, but with max_imu_gap_s = 0.05 from the TOML every sample would be a gap."""
    (tmp_path / "params.json").write_text('{"params": {"CMP_IMU_HZ": 10.0, "CMP_ATT_HZ": 20.0}}')
    cfg = config_from_dict({"filter": {"max_imu_gap_s": 0.05}, "state_directory": str(tmp_path)})
    with caplog.at_level(logging.WARNING, logger="companion.onboard.params"):
        assert load_persisted(cfg) == {}
    assert cfg.imu.rate_hz == 100.0 and cfg.outputs.attitude_hz == 50.0
    (tmp_path / "params.json").write_text('{"params": {"CMP_IMU_HZ": 10.0, "CMP_ATT_HZ": 20.0}}')
    cfg = config_from_dict({"state_directory": str(tmp_path)})  # the default gap, 0.5 s: both apply
    assert load_persisted(cfg) == {"CMP_IMU_HZ": 10.0, "CMP_ATT_HZ": 20.0}
    assert cfg.imu.rate_hz == 10.0 and cfg.outputs.attitude_hz == 20.0


def test_run_with_a_bad_file_exits_2_with_one_line(tmp_path: Path) -> None:
    """`[recording] foxglove_port = 70000` used to pass the loader and end in an OverflowError traceback."""
    p = tmp_path / "c.toml"
    p.write_text("[recording]\nfoxglove_port = 70000\n")
    cmd = [str(BIN / "companion"), "run", "--config", str(p), "--no-zenoh", "--link", f"udpin:127.0.0.1:{free_port()}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "'recording.foxglove_port'" in lines[0], r.stderr
