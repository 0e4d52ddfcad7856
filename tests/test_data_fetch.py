"""``companion data fetch`` against a local ``file://`` mirror built from the team's copy of the data, in the layout
of the public originals (the EuRoC ASL zip, the GitHub files at their pinned commits): the fetch must give back the
team's copy byte for byte; a changed upstream file, a missing original and a bad name are one clear line each.
And the lookup order (COMPANION_DATA, ../shared/data, the cache) that the commands and the tests share."""

from __future__ import annotations

import csv
import io
import shutil
import urllib.parse
import zipfile
from pathlib import Path

import numpy as np
import pytest

from companion.analysis.data import fetch, paths
from companion.cli import main as cli_main

from .conftest import shared_data


def _mirror_path(root: Path, url: str) -> Path:
    u = urllib.parse.urlsplit(url)
    p = root / u.netloc / u.path.lstrip("/")
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


def _euroc_zip(src: Path, dest: Path) -> None:
    """An ASL-format archive whose cut is ``src``: the 200 Hz ground truth is the 20 Hz rows with rows in between
    (printed at full precision, as the original is), the IMU file whole, every camera row indexed but only the
    kept frames' images present (the rest of the zip is not read)."""
    truth = np.loadtxt(src / "truth_20hz.csv", delimiter=",", skiprows=1, dtype=str)
    rows = []
    for a, b in zip(truth, [*truth[1:], truth[-1]], strict=True):
        rows.append(",".join([a[0]] + [f"{float(v):.17g}" for v in a[1:]]))
        for k in range(1, fetch.EUROC_TRUTH_EVERY):  # in between: anything; it is dropped
            t = int(a[0]) + k * 5_000_000
            mid = [float(x) + (float(y) - float(x)) * k / 10 for x, y in zip(a[1:], b[1:], strict=True)]
            rows.append(",".join([str(t)] + [f"{v:.17g}" for v in mid]))
    gt = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], ...\r\n" + "\r\n".join(rows) + "\r\n"
    index = list(csv.reader(io.StringIO((src / "cam0" / "index.csv").read_text())))
    extra = [[str(int(index[-1][0]) + 50_000_000 * k), f"{int(index[-1][0]) + 50_000_000 * k}.png"] for k in (1, 2)]
    cam = "\r\n".join(",".join(r) for r in index + extra) + "\r\n"
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("mav0/imu0/data.csv", (src / "imu0.csv").read_bytes().replace(b"\n", b"\r\n"))
        z.write(src / "imu0_sensor.yaml", "mav0/imu0/sensor.yaml")
        z.write(src / "cam0_sensor.yaml", "mav0/cam0/sensor.yaml")
        z.write(src / "body.yaml", "mav0/body.yaml")
        z.writestr("mav0/state_groundtruth_estimate0/data.csv", gt)
        z.writestr("mav0/cam0/data.csv", cam)
        for _, name in index[1:]:
            z.write(src / "cam0" / name, f"mav0/cam0/data/{name}")


@pytest.fixture(scope="module")
def mirror(tmp_path_factory) -> Path:
    data = shared_data()
    root = tmp_path_factory.mktemp("mirror")
    _euroc_zip(data / "euroc_v1_01", _mirror_path(root, fetch.EUROC_URL))
    rtk = fetch.DATASETS["rtk_drive"].originals
    for url in rtk:
        shutil.copyfile(data / "rtk_drive" / Path(url).name, _mirror_path(root, url))
    log, tlog = fetch.DATASETS["mavlink"].originals
    shutil.copyfile(data / "mavlink" / "arducopter_real_log171.bin", _mirror_path(root, log))
    shutil.copyfile(data / "mavlink" / "sitl_vtol.tlog", _mirror_path(root, tlog))
    return root


def _same_tree(a: Path, b: Path, skip: tuple[str, ...] = ()) -> None:
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name not in skip)
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert fa == fb
    for rel in fa:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_fetch_from_a_mirror_gives_the_team_copy_byte_for_byte(mirror: Path, tmp_path: Path, capsys) -> None:
    dest = tmp_path / "cache"
    assert cli_main(["data", "fetch", "--mirror", mirror.as_uri(), "--dest", str(dest)]) == 0
    out = capsys.readouterr().out
    assert out.count("(checked)") == 3 and "sha256" in out
    data = shared_data()
    # truth_200hz.txt is the team's extra (a TUM-format copy from elsewhere); nothing reads it.
    _same_tree(data / "euroc_v1_01", dest / "euroc_v1_01", skip=("truth_200hz.txt",))
    _same_tree(data / "rtk_drive", dest / "rtk_drive")
    _same_tree(data / "mavlink", dest / "mavlink")
    assert not (dest / "_downloads").exists()
    # A second fetch finds everything in place and checked, downloads nothing.
    assert cli_main(["data", "fetch", "--mirror", (tmp_path / "nowhere").as_uri(), "--dest", str(dest)]) == 0
    assert capsys.readouterr().out.count("already in") == 3


def test_a_changed_upstream_file_is_one_line_and_nothing_is_installed(mirror: Path, tmp_path: Path, capsys) -> None:
    bad = tmp_path / "mirror"
    shutil.copytree(mirror, bad)
    p = _mirror_path(bad, fetch.DATASETS["mavlink"].originals[1])
    p.write_bytes(p.read_bytes()[:-1])
    dest = tmp_path / "cache"
    assert cli_main(["data", "fetch", "--mirror", bad.as_uri(), "--dest", str(dest), "--only", "mavlink"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "sitl_vtol.tlog has sha256" in err
    assert not (dest / "mavlink").exists() and not list(dest.glob(".mavlink.*"))


def test_missing_original_and_bad_name(tmp_path: Path, capsys) -> None:
    dest = tmp_path / "cache"
    assert cli_main(["data", "fetch", "--mirror", tmp_path.as_uri(), "--dest", str(dest), "--only", "rtk_drive"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot download" in err and "LICENSE" in err
    assert cli_main(["data", "fetch", "--only", "kitti"]) == 2
    assert "unknown dataset kitti" in capsys.readouterr().err


def test_lookup_order(tmp_path: Path, monkeypatch, capsys) -> None:
    mine = tmp_path / "mine"
    (mine / "mavlink").mkdir(parents=True)
    monkeypatch.setenv("COMPANION_DATA", str(mine))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert paths.roots()[0] == mine and paths.roots()[-1] == tmp_path / "xdg" / "companion" / "data"
    assert paths.find("mavlink") == mine / "mavlink"  # the user's own copy first
    assert paths.find("nothing_like_this") is None
    with pytest.raises(paths.DataNotFoundError, match="make data"):
        paths.require("nothing_like_this")
    assert cli_main(["data", "where"]) == 0
    assert f"mavlink: {mine / 'mavlink'}" in capsys.readouterr().out


def test_validations_without_data_exit_2_with_one_line(tmp_path: Path, monkeypatch, capsys) -> None:
    """Where no data is found the validations say so and what to run; they do not fail on a missing path deep in a
    loader (a fresh clone without ../shared)."""
    monkeypatch.setattr(paths, "roots", lambda: [tmp_path / "none"])
    assert cli_main(["validate", "euroc", "--out", str(tmp_path / "e"), "--no-peer"]) == 2
    assert cli_main(["validate", "rtk", "--out", str(tmp_path / "r"), "--no-peer"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all("not found" in e and "make data" in e for e in err), err
