"""Recording faults: a write error (full disk, failing card) stops the recording, never the service; `recover` and
`replay` never write over their own input.

The disk fills for real where it can: a small tmpfs (we may run as root), else a file-size limit on the process
(RLIMIT_FSIZE: a write past it fails with EFBIG, as one past a full disk does with ENOSPC), and in-process the writer
is pointed at /dev/full (every write ENOSPC) through foxglove's own MCAP writer."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import types
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import companion.onboard.recording as recording
from companion.onboard.config import load_config
from companion.record.recover import recover
from companion.record.replay import Replayer, ReplayError

from .conftest import shared_data
from .e2e_util import BIN, free_port, process

_RNG = np.random.default_rng(7)


def _frame(n: int = 300) -> bytes:
    return _RNG.bytes(n)  # incompressible


def _mcap_messages(path: Path) -> int:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))


@contextlib.contextmanager
def _small_disk(path: Path, kib: int) -> Iterator[bool]:
    """A ``kib`` KiB tmpfs mounted at ``path`` (True), or False where mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    cmd = ["mount", "-t", "tmpfs", "-o", f"size={kib}k", "tmpfs", str(path)]
    mounted = shutil.which("mount") is not None and subprocess.run(cmd, capture_output=True).returncode == 0
    try:
        yield mounted
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _file_limit(kib: int) -> dict:
    """Popen keywords limiting every file the child writes to ``kib`` KiB: a write past it fails (EFBIG)."""

    def preexec() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, kib * 1024))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the error, not death

    return {"preexec_fn": preexec}


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> _Clock:
    c = _Clock()
    fake = types.SimpleNamespace(monotonic=lambda: c.t, monotonic_ns=time.monotonic_ns, time_ns=time.time_ns,
                                 strftime=time.strftime, gmtime=time.gmtime)  # fmt: skip
    monkeypatch.setattr(recording, "time", fake)
    return c


@pytest.fixture
def full_disk(monkeypatch: pytest.MonkeyPatch) -> dict:
    """``state["full"] = True``: files the recorder opens from then on go to /dev/full (every write fails with
    ENOSPC inside foxglove's writer) and the disk reports no free space."""
    import foxglove

    state = {"full": False}
    real = foxglove.open_mcap

    def open_mcap(path: str, **kw):
        if not state["full"]:
            return real(path, **kw)
        Path(path).touch()
        return real("/dev/full", allow_overwrite=True, **kw)

    monkeypatch.setattr(recording.foxglove, "open_mcap", open_mcap)
    monkeypatch.setattr(recording.Recorder, "_free_bytes", lambda self: 0 if state["full"] else 10 * 2**30,
                        raising=False)  # fmt: skip
    return state


# -- write errors -------------------------------------------------------------------------------------------------
def test_write_error_in_flight_is_counted_not_recursed(tmp_path: Path) -> None:
    """The writer fails mid-file with the recorder's log handler installed, as in `companion run`. foxglove logs a
    warning for each message it refuses; the handler wrote that warning into the failing writer, which warned
    again, until the stack overflowed (SIGSEGV). Now: one stop, counted, announced once, the process carries on.
    In a child process (the old code kills it) whose files may not pass 64 KiB."""
    script = textwrap.dedent(f"""
        import json, logging, os, resource
        resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536))
        logging.basicConfig(level=logging.INFO)
        from companion.onboard.recording import Recorder, RecorderLogHandler, RecordingConfig
        rec = Recorder(RecordingConfig(directory={str(tmp_path)!r}, flush_interval_s=0.0))
        logging.getLogger().addHandler(RecorderLogHandler(rec))
        rng = __import__("random").Random(1)
        for i in range(4000):  # 1.2 MB of incompressible frames, 20 per tick
            rec.mavlink_in(rng.randbytes(300))
            logging.getLogger("companion").info("line %d", i)
            if i % 20 == 0:
                rec.tick()
        rec.close()
        print(json.dumps({{"state": rec.state(), "events": list(rec.events)}}))
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, (r.returncode, r.stderr[-3000:])
    out = json.loads(r.stdout.strip().splitlines()[-1])
    st = out["state"]
    assert st["state"] == "stopped" and st["write_errors"] == 1, st
    assert out["events"] == [[30, "recording stopped: write error"]]  # logging.WARNING, once
    assert st["unrecorded_frames"] > 3000, st  # everything after the stop, counted
    assert r.stderr.count("error logging message") <= 1, r.stderr[-2000:]  # the flood of foxglove warnings is cut
    [f] = tmp_path.glob("companion-*.mcap")
    n, why = recover(f, tmp_path / "ok.mcap")  # what reached the disk before the error is kept
    assert n > 50, (n, why)


def test_disk_full_at_rotation_backs_off_and_resumes(tmp_path: Path, clock: _Clock, full_disk: dict) -> None:
    """The disk fills: the next file cannot be started (rotation every flush here). Recording stops, counted and
    announced once; the service's tick never raises; reopening waits while the disk is full, backing off 2, 4,
    8 ... s; once there is room again, a new valid file and "recording resumed"."""
    rec = recording.Recorder(recording.RecordingConfig(directory=str(tmp_path), max_file_mb=1e6, max_file_s=0.0,
                                                       flush_interval_s=0.0))  # fmt: skip
    rec.mavlink_in(_frame())
    first = rec.path
    full_disk["full"] = True
    clock.t += 1
    rec.tick()  # rotation: the old file closes fine, the new one cannot be written
    assert rec.state()["state"] == "stopped" and rec.write_errors == 1
    assert list(rec.events) == [(30, "recording stopped: disk full")]
    assert _mcap_messages(first) == 1  # the file before the error is whole
    assert not any(p != first for p in tmp_path.glob("companion-*.mcap"))  # the failed one (a header) removed
    for _ in range(5):
        rec.mavlink_in(_frame())
    tries = []
    for _ in range(160):  # 40 s at 0.25 s ticks, still full: no reopening, no new announcement
        clock.t += 0.25
        before = rec._backoff_s
        rec.tick()
        if rec._backoff_s != before:
            tries.append(round(clock.t - 1001, 1))
    assert tries == [2.0, 6.0, 14.0, 30.0], tries  # back-off 2, 4, 8, 16 s
    assert rec.write_errors == 1 and len(rec.events) == 1
    full_disk["full"] = False
    clock.t += 60
    rec.tick()
    assert rec.state()["state"] == "recording" and rec.path != first
    assert list(rec.events)[1:] == [(20, "recording resumed")]
    rec.mavlink_in(_frame())
    rec.close()
    assert _mcap_messages(rec.path) == 1 and rec.state()["unrecorded_frames"] == 5


def test_disk_full_at_start_carries_on(tmp_path: Path, clock: _Clock, full_disk: dict) -> None:
    """A full disk when recording starts (the configuration metadata cannot be written): no exception (it was a
    FoxgloveError out of write_metadata), recording stopped and announced, retried later."""
    full_disk["full"] = True
    rec = recording.Recorder(recording.RecordingConfig(directory=str(tmp_path)))
    assert rec.state()["state"] == "stopped" and list(rec.events) == [(30, "recording stopped: disk full")]
    rec.mavlink_in(_frame())
    rec.tick()
    rec.close()
    assert rec.unrecorded_frames == 1 and not list(tmp_path.glob("*.mcap"))


def test_replay_out_on_a_full_disk_is_one_error(tmp_path: Path, full_disk: dict) -> None:
    """`replay --out` on a full disk: a ReplayError (one line, exit 2) and no partial file, not a FoxgloveError
    traceback out of close()."""
    log = shared_data("mavlink", "sitl_vtol.tlog")
    full_disk["full"] = True
    out = tmp_path / "out" / "r.mcap"
    with pytest.raises(ReplayError, match="cannot be written"):
        Replayer(load_config(None), allow_slow_imu=True, progress=False, out_mcap=out).run(log)
    assert not list(out.parent.glob("*.mcap"))


@pytest.mark.live
@pytest.mark.parametrize("when", ["at_start", "in_flight"])
def test_run_with_the_disk_full(tmp_path: Path, when: str) -> None:
    """`companion run` recording to a small disk (tmpfs, or the file-size limit where mounting is not allowed).
    in_flight: 40 s of a simulated flight at 4×; the disk fills at about 20 s. Before, the service died (SIGSEGV,
    no health file). Now outputs keep flowing to the end, the ground hears "recording stopped" once, health
    counts it. at_start: the disk is full before the first file; before, a traceback and exit 1; now one line on
    stderr and the service runs without recording."""
    rec_dir = tmp_path / "disk"
    port = free_port()
    kib = 448
    with _small_disk(rec_dir, kib) as mounted:
        limit = None
        if not mounted and when == "at_start":  # a file limit that stops the metadata would stop the logs too
            pytest.skip("cannot mount a tmpfs here: test_disk_full_at_start_carries_on covers it in-process")
        elif not mounted:
            limit = _file_limit(kib)
        elif when == "at_start":
            with contextlib.suppress(OSError), (rec_dir / "filler").open("wb") as f:  # fill the disk
                f.write(bytes(kib * 1024 + 4096))
        comp = [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{port}", "--no-zenoh", "--record-dir",
                str(rec_dir), "--health-file", str(tmp_path / "health.json")]  # fmt: skip
        sim = [str(BIN / "companion-sitl"), "--link", f"udpout:127.0.0.1:{port}", "--speedup", "4", "--duration",
               "40" if when == "in_flight" else "8", "--seed", "5", "--score", str(tmp_path / "score.json"),
               "--trace", str(tmp_path / "trace.csv")]  # fmt: skip
        with process(comp, tmp_path / "comp.log", **(limit or {})) as p:
            time.sleep(1.5)
            r = subprocess.run(sim, capture_output=True, timeout=120)
            assert r.returncode == 0, r.stdout[-2000:]
            time.sleep(0.3)
            assert p.poll() is None, (tmp_path / "comp.log").read_text()[-3000:]  # still running
        assert p.returncode == 0, (tmp_path / "comp.log").read_text()[-3000:]
    log_text = (tmp_path / "comp.log").read_text()
    health = json.loads((tmp_path / "health.json").read_text())
    score = json.loads((tmp_path / "score.json").read_text())
    st = health["recording"]
    assert st["state"] == "stopped" and st["write_errors"] == 1, st
    assert st["unrecorded_frames"] > 0
    texts = [(s["t_s"], s["text"]) for s in score["statustext"] if "recording" in s["text"]]
    assert len(texts) == 1 and texts[0][1].startswith("companion: recording stopped: "), texts
    t_stop, duration = texts[0][0], score["duration_s"]
    said = [ln for ln in log_text.splitlines() if "WARNING" in ln and "recording" in ln]
    assert len(said) == 1 and "recording stopped" in said[0], said  # one line
    assert "Traceback" not in log_text and log_text.count("error logging message") <= 1, log_text[-3000:]
    # ATTITUDE keeps coming after the stop: every 20 ms of sensor time to the end of the flight
    with (tmp_path / "trace.csv").open() as f:
        att_t = [float(row["t_s"]) for row in csv.DictReader(f) if row["quantity"] == "roll"]
    after = [t for t in att_t if t > t_stop + 0.5]
    print(f"\ndisk full {when}: recording stopped at sim {t_stop:.1f} s, {len(after)} ATTITUDE after it "
          f"({(duration - t_stop - 0.5) * 50:.0f} expected at 50 Hz), unrecorded frames {st['unrecorded_frames']}, "
          f"roll/pitch/yaw RMS {score['attitude']}")  # fmt: skip
    assert len(after) >= 0.9 * (duration - t_stop - 0.5) * 50, (len(after), t_stop, duration)
    if when == "in_flight":
        assert 10 < t_stop < 35, t_stop
    else:
        assert t_stop < 5, t_stop


# -- outputs that are their own input ---------------------------------------------------------------------------
def _small_recording(path: Path) -> Path:
    rec = recording.Recorder(recording.RecordingConfig(directory=str(path.parent)))
    for _ in range(50):
        rec.mavlink_in(_frame())
    rec.close()
    rec.path.rename(path)
    return path


@pytest.mark.parametrize("alias", ["same", "symlink", "hardlink"])
def test_recover_refuses_its_own_input(tmp_path: Path, alias: str) -> None:
    """`companion recover F F` opened F for writing before reading it: 1,255,363 bytes became 303 and "recovered 0
    messages". The output may not be the input under any name (same inode); F is untouched."""
    f = _small_recording(tmp_path / "F.mcap")
    data = f.read_bytes()
    out = {"same": f, "symlink": tmp_path / "L.mcap", "hardlink": tmp_path / "H.mcap"}[alias]
    if alias == "symlink":
        out.symlink_to(f.name)
    elif alias == "hardlink":
        os.link(f, out)
    r = subprocess.run([str(BIN / "companion"), "recover", str(f), str(out)], capture_output=True, text=True,
                       timeout=60)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "itself" in r.stderr, r
    assert f.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted({"F.mcap", out.name})  # no temporary left behind


def test_recover_replaces_the_output_only_when_done(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The output is written beside it and renamed: an existing OUT survives a recovery that fails midway."""
    import companion.record.recover as rv

    f = _small_recording(tmp_path / "F.mcap")
    out = tmp_path / "out.mcap"
    out.write_bytes(b"previous")

    def broken(src, fh):
        fh.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(rv, "_copy", broken)
    with pytest.raises(OSError):
        recover(f, out)
    assert out.read_bytes() == b"previous" and sorted(p.name for p in tmp_path.iterdir()) == ["F.mcap", "out.mcap"]
    monkeypatch.undo()
    n, _ = recover(f, out)
    assert n == 50 and _mcap_messages(out) == 50
    assert out.stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


@pytest.mark.parametrize("alias", ["same", "symlink"])
@pytest.mark.parametrize("option", ["--out", "--csv"])
def test_replay_refuses_to_write_over_its_input(tmp_path: Path, option: str, alias: str) -> None:
    """`replay X --out X` replaced X with the replay's recording (and a refused X was deleted as "its" output);
    `--csv X` overwrote it. Refused, by inode (the same path or a symbolic link), X untouched."""
    f = _small_recording(tmp_path / "F.mcap")
    data = f.read_bytes()
    out = f if alias == "same" else tmp_path / "L"
    if alias == "symlink":
        out.symlink_to(f.name)
    r = subprocess.run([str(BIN / "companion"), "replay", str(f), option, str(out), "--quiet"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "is the input" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert f.read_bytes() == data
