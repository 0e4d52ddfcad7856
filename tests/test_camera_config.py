"""config/camera.toml: the shipped file is the built-in defaults; bad keys, types and values name the key."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.camera.config import load_camera_config

from .config_util import config_error

SHIPPED = Path(__file__).resolve().parents[1] / "config" / "camera.toml"


def test_shipped_config_is_the_builtin_defaults() -> None:
    shipped, builtin = load_camera_config(SHIPPED), load_camera_config(None)
    assert shipped.camera == builtin.camera and shipped.tracker == builtin.tracker and shipped.zenoh == builtin.zenoh
    assert np.array_equal(shipped.mount.C_b_c, builtin.mount.C_b_c)
    assert shipped.mount.lever_arm_b_m == builtin.mount.lever_arm_b_m
    for k in (
        "vehicle",
        "source",
        "fps",
        "sim_queue_size",
        "time_offset_file",
        "time_offset_max_age_s",
        "capture_delay_s",
        "status_interval_s",
        "wait_subscriber_s",
    ):
        assert getattr(shipped, k) == getattr(builtin, k), k
    # What `companion install-systemd` installs names a real camera (the simulator is `--source sim`).
    assert builtin.source == "v4l2:/dev/video0"
    # The simulator's camera: 640x480, 40° horizontal field of view.
    assert builtin.camera.fx_px == pytest.approx(320 / math.tan(math.radians(20)))


def test_every_key_is_documented_with_a_comment() -> None:
    for line in SHIPPED.read_text().splitlines():
        if "=" in line and not line.lstrip().startswith("#"):
            assert "#" in line, line


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("bogus = 1\n", "'bogus'"),
        ("[camera]\nfx_px = 'big'\n", "'camera.fx_px'"),
        ("[camera]\nwidth_px = 640.5\n", "'camera.width_px'"),
        ("[camera]\ndistortion = 'fisheye'\n", "'camera.distortion'"),
        ("[camera]\ndistortion = 'equidistant'\ndistortion_coeffs = [0.1, 0.2]\n", "'camera.distortion_coeffs'"),
        ("[camera]\ndistortion_coeffs = ['a']\n", "'camera.distortion_coeffs'"),
        ("[camera]\nsigma_px = 0\n", "'camera.sigma_px'"),
        ("[camera]\ncx_px = 900\n", "'camera.cx_px'"),
        ("[tracker]\nmax_tracks = 0\n", "'tracker.max_tracks'"),
        ("[tracker]\nredetect_fraction = 1.5\n", "'tracker.redetect_fraction'"),
        ("[tracker]\nnope = 1\n", "'tracker.nope'"),
        ("[mount]\nC_b_c = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]\n", "'mount.C_b_c'"),
        ("[mount]\nlever_arm_b_m = [1, 2]\n", "'mount.lever_arm_b_m'"),
        ("[zenoh]\nconnect = 'tcp/127.0.0.1:7447'\n", "'zenoh.connect'"),
        ("[zenoh]\nconnect = ['127.0.0.1:7447']\n", "'zenoh.connect'"),
        ("[zenoh]\nmode = 'router'\n", "'zenoh.mode'"),
        ("fps = -1\n", "'fps'"),
        ("fps = nan\n", "'fps'"),
        ("[camera]\nfx_px = inf\n", "'camera.fx_px'"),
        ("[camera]\ncx_px = nan\n", "'camera.cx_px'"),
        ("[camera]\ndistortion = 'radtan'\ndistortion_coeffs = [0.1, nan, 0, 0]\n", "'camera.distortion_coeffs'"),
        ("[mount]\nC_b_c = [[nan, 0, 0], [0, 1, 0], [0, 0, 1]]\n", "'mount.C_b_c'"),
        ("[mount]\nlever_arm_b_m = [inf, 0, 0]\n", "'mount.lever_arm_b_m'"),
        ("camera = 3\n", "'camera'"),
        ("[camera\n", "c.toml"),
    ],
)
def test_bad_config_names_the_key(tmp_path: Path, text: str, fragment: str) -> None:
    assert fragment in config_error(tmp_path, text, load_camera_config)


def test_euroc_style_config_loads(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text(
        "[camera]\nwidth_px = 752\nheight_px = 480\nfx_px = 458.654\nfy_px = 457.296\ncx_px = 367.215\n"
        "cy_px = 248.375\ndistortion = 'radtan'\n"
        "distortion_coeffs = [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n"
    )
    cfg = load_camera_config(p)
    assert cfg.camera.distortion_coeffs == [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    assert cfg.camera.K[0, 2] == 367.215
