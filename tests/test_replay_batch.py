"""`companion replay LOG... | DIR` (a batch, one row per log) and the executor it shares with the Monte Carlo: the rows
of a run on a Dask LocalCluster on loopback equal the serial run's; a bad log is a row with its error."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from companion.analysis import parallel
from companion.cli import main
from companion.onboard.config import load_config
from companion.record.replay import Replayer
from companion.record.replay_batch import COLUMNS, TIMING, BatchOptions, find_logs, run_batch_rows

PROFILE = "paper-raw-imu"  # the simulator's IMU


def _write_tlog(path: Path, seed: int, duration_s: float) -> int:
    """A simulated flight as a tlog: HEARTBEAT, RAW_IMU 100 Hz, GPS_RAW_INT, and the truth's ATTITUDE at 10 Hz as
    the autopilot's own (the reference a row is scored against). Returns the number of RAW_IMU messages."""
    from sitl.mavlink_io import attitude, write_tlog
    from sitl.scenarios import make_scenario, simulate

    sim = simulate(make_scenario("paper", duration_s=duration_s), seed, camera=False)

    def truth_attitude(enc, n: int, t_us: int) -> list:
        return [] if n % 10 else [attitude(enc, t_us, sim.truth.state([t_us * 1e-6]).euler_rad[0], np.zeros(3))]

    return write_tlog(path, sim, truth_attitude)


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> tuple[Path, dict[str, int]]:
    """A folder of logs: two good flights (one in a subfolder), a log cut in a frame, a file that is no log, and a
    file the folder scan passes over (no log suffix)."""
    d = tmp_path_factory.mktemp("archive")
    (d / "sub").mkdir()
    n = {"a.tlog": _write_tlog(d / "a.tlog", 1, 40.0), "sub/b.tlog": _write_tlog(d / "sub" / "b.tlog", 2, 30.0)}
    data = (d / "a.tlog").read_bytes()
    (d / "cut.tlog").write_bytes(data[: len(data) // 2 + 7])
    (d / "junk.bin").write_bytes(b"not a DataFlash log at all")
    (d / "notes.txt").write_text("not a log")
    return d, n


@pytest.fixture(scope="module")
def cluster():
    """A Dask LocalCluster of two worker processes on loopback, as a user's cluster would be (``--cluster``)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      scheduler_kwargs=parallel.LOOPBACK_SCHEDULER) as c:  # fmt: skip
        yield c.scheduler_address


def _opts() -> BatchOptions:
    return BatchOptions(load_config(None, PROFILE), compare_after_s=5.0)


def _untimed(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def serial_rows(archive) -> list[dict]:
    d, _ = archive
    return run_batch_rows(find_logs([str(d)]), _opts())


def test_the_folder_gives_its_logs_sorted_and_a_named_file_always(archive) -> None:
    d, _ = archive
    assert [p.relative_to(d).as_posix() for p in find_logs([str(d)])] == ["a.tlog", "cut.tlog", "junk.bin",
                                                                          "sub/b.tlog"]  # fmt: skip
    assert find_logs([str(d / "notes.txt")]) == [d / "notes.txt"]


def test_each_row_is_what_the_single_replay_gives(archive, serial_rows) -> None:
    d, n = archive
    rows = {Path(r["file"]).relative_to(d).as_posix(): r for r in serial_rows}
    assert all(set(r) == set(COLUMNS) for r in serial_rows)
    for name in ("a.tlog", "sub/b.tlog"):
        r = rows[name]
        res = Replayer(load_config(None, PROFILE), progress=False).run(d / name)
        assert (r["status"], r["error"], r["kind"]) == ("ok", None, "tlog")
        assert r["imu_samples"] == n[name] == res.imu.n
        assert r["estimates"] == len(res.estimates) > 0
        assert r["final_sd_yaw_deg"] == float(np.degrees(res.estimates[-1][1].sd_euler_rad[2]))
        c = res.service.nav.counters
        assert r["gps_pos_fused"] == c["gps_pos.fused"] + c["gps_pos.fused_reset"] > 0
        assert r["gps_vel_gated"] == c["gps_vel.gated"]
        # scored against the log's own ATTITUDE (the truth here): the paper flight converges well under a degree
        assert r["reference"] == "autopilot ATTITUDE"
        assert 0.0 < r["ref_roll_rms_deg"] < 1.0 and 0.0 < r["ref_pitch_rms_deg"] < 1.0
        assert r["duration_s"] == pytest.approx(n[name] / 100.0, abs=0.02)
    cut = rows["cut.tlog"]
    assert cut["status"] == "truncated" and "truncated" in cut["error"] and cut["estimates"] > 0
    junk = rows["junk.bin"]
    assert junk["status"] == "refused" and "junk.bin" in junk["error"] and junk["estimates"] is None


def test_the_rows_on_a_local_cluster_equal_the_serial_rows(archive, serial_rows, cluster) -> None:
    d, _ = archive
    rows = run_batch_rows(find_logs([str(d)]), _opts(), cluster=cluster)
    assert _untimed(rows) == _untimed(serial_rows)
    assert all(r["replay_s"] > 0 for r in rows)


def test_the_command_on_two_local_processes(archive, serial_rows, tmp_path) -> None:
    """--jobs 2: a LocalCluster of the command's own; the CSV and the JSON hold the serial run's rows; a row that
    failed makes exit status 1."""
    d, _ = archive
    out_csv, out_json = tmp_path / "rows.csv", tmp_path / "rows.json"
    with contextlib.redirect_stdout(io.StringIO()) as out:
        rc = main(["replay", str(d), "--imu-profile", PROFILE, "--compare-after", "5", "--jobs", "2", "--quiet",
                   "--summary-csv", str(out_csv), "--summary-json", str(out_json)])  # fmt: skip
    assert rc == 1
    text = out.getvalue()
    assert "4 logs replayed on 2 local worker processes" in text and "2 replayed whole" in text
    assert "refused: " in text and "truncated: " in text
    assert _untimed(json.loads(out_json.read_text())) == _untimed(serial_rows)
    with out_csv.open() as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == COLUMNS and len(table) == 4
    by = {Path(r["file"]).name: r for r in table}
    assert by["junk.bin"]["status"] == "refused" and by["junk.bin"]["estimates"] == ""
    assert int(by["a.tlog"]["estimates"]) == next(r for r in serial_rows if r["file"].endswith("a.tlog"))["estimates"]


def test_a_batch_of_good_logs_exits_0(archive, tmp_path) -> None:
    d, _ = archive
    for name in ("a.tlog", "sub/b.tlog"):
        shutil.copy(d / name, tmp_path / Path(name).name)
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["replay", str(tmp_path / "a.tlog"), str(tmp_path / "b.tlog"), "--imu-profile", PROFILE]) == 0


@pytest.mark.parametrize("extra", [["--csv", "x.csv"], ["--out", "x.mcap"], ["--plot", "p"], ["--jobs", "0"]])
def test_what_a_batch_refuses(archive, extra, capsys) -> None:
    d, _ = archive
    assert main(["replay", str(d), "--quiet", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("companion: error: "), err


def test_a_folder_without_logs_and_a_cluster_that_does_not_answer(tmp_path, capsys, monkeypatch) -> None:
    (tmp_path / "notes.txt").write_text("x")
    assert main(["replay", str(tmp_path)]) == 2
    assert "no logs" in capsys.readouterr().err
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT_S", 1.0)
    (tmp_path / "a.tlog").write_bytes(b"x")
    assert main(["replay", str(tmp_path), "--cluster", f"tcp://127.0.0.1:{port}", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot start or reach the Dask scheduler" in err[0], err


def test_run_all_keeps_the_order_and_each_calls_exception(cluster) -> None:
    calls = [(4.0,), (-1.0,), (9.0,)]
    for where in ({}, {"cluster": cluster}):
        got = parallel.run_all(math.sqrt, calls, **where)
        assert [f.result() for f in (got[0], got[2])] == [2.0, 3.0]
        assert isinstance(got[1].exception(), ValueError)


def test_the_monte_carlo_on_a_cluster_equals_the_serial_runs(tmp_path, cluster) -> None:
    from companion.analysis.experiment import run_experiment

    serial = run_experiment(tmp_path / "serial", vision=False, seed=3, runs=2, progress=False)
    spread = run_experiment(tmp_path / "cluster", vision=False, seed=3, runs=2, progress=False, cluster=cluster)
    assert spread == serial
    assert serial["runs"][1]["seed"] == 4 and serial["summary"]["runs"] == 2
    assert (tmp_path / "cluster" / "errors.csv").read_bytes() == (tmp_path / "serial" / "errors.csv").read_bytes()
