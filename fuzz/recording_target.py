"""Fuzz target 4: the recorder under write errors, then ``recover`` on the files it left, damaged, with outputs
that may be the input under another name.

A program drives one :class:`companion.onboard.recording.Recorder` (fresh directory, a fake monotonic clock, files that
rotate after 0–2 s): frames in and out, track payloads, log lines and health records of arbitrary bytes; ticks
after 0 to 70 s; the disk turning full (every file opened from then on is /dev/full, so foxglove's own writer
fails with ENOSPC; free space 0) and free again. Then one file it left is cut or has bytes flipped and is given
to ``recover`` with an output that is a new path, the input itself, a symbolic or a hard link to it.

Properties checked by :func:`run_program`:
1. no recorder call raises, whatever fails underneath; stopped ⇔ no open writer;
2. every stop is counted (``write_errors``) and announced once: the events alternate "recording stopped: …" and
   "recording resumed", starting with a stop; frames logged while stopped are counted (``unrecorded_frames``);
3. every file left after ``close()`` is a valid MCAP (summary readable): failed files are removed, none is
   half-written;
4. ``recover`` never changes its input; an output that is the input by inode raises ``SameFileError`` and
   writes nothing; otherwise the output is a valid MCAP with as many messages as it reports, no temporary left.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import shutil
import types
from dataclasses import dataclass, field
from pathlib import Path
from unittest import mock

from .common import Reader, scratch_dir

OPS = ("mavlink_in", "mavlink_in", "mavlink_out", "tracks_in", "log_line", "health", "tick", "tick", "tick",
       "full", "room")  # fmt: skip
STEPS_S = (0.0, 0.05, 0.9, 1.0, 2.5, 5.0, 70.0)
ALIASES = ("new", "new", "same", "symlink", "hardlink")
MAX_OPS = 40


@dataclass
class Op:
    kind: str
    data: bytes = b""
    step_s: float = 0.0


@dataclass
class Program:
    max_file_s: float = 1.0
    ops: list[Op] = field(default_factory=list)
    damage: str = "none"  # none | cut | flip
    at: float = 0.5  # where, as a share of the file
    alias: str = "new"


def program_from_bytes(data: bytes) -> Program:
    r = Reader(data)
    prog = Program(max_file_s=r.choice((0.0, 0.5, 1.0, 2.0, 1e9)), damage=r.choice(("none", "cut", "cut", "flip")),
                   at=r.u8() / 255, alias=r.choice(ALIASES))  # fmt: skip
    while not r.exhausted and len(prog.ops) < MAX_OPS:
        kind = r.choice(OPS)
        prog.ops.append(Op(kind, r.blob(96) if kind in ("mavlink_in", "mavlink_out", "tracks_in", "log_line") else b"",
                           r.choice(STEPS_S) if kind == "tick" else 0.0))  # fmt: skip
    return prog


class _Disk:
    def __init__(self) -> None:
        self.full = False


def run_program(prog: Program) -> None:
    import foxglove

    from companion.onboard import recording
    from companion.record.recover import recover

    work = Path(scratch_dir("companion-fuzz-rec-"))
    d = work / "rec"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    disk, clock = _Disk(), [1000.0]
    real_open = foxglove.open_mcap

    def open_mcap(path: str, **kw):
        if not disk.full:
            return real_open(path, **kw)
        Path(path).touch()
        return real_open("/dev/full", allow_overwrite=True, **kw)

    fake_time = types.SimpleNamespace(monotonic=lambda: clock[0], monotonic_ns=lambda: int(clock[0] * 1e9),
                                      time_ns=lambda: int(clock[0] * 1e9), strftime=recording.time.strftime,
                                      gmtime=recording.time.gmtime)  # fmt: skip
    with contextlib.ExitStack() as stack:
        stack.enter_context(mock.patch.object(recording.foxglove, "open_mcap", open_mcap))
        stack.enter_context(mock.patch.object(recording, "time", fake_time))
        stack.enter_context(mock.patch.object(recording.Recorder, "_free_bytes",
                                              lambda self: 0 if disk.full else 1 << 40))  # fmt: skip
        cfg = recording.RecordingConfig(directory=str(d), max_file_mb=1e6, max_file_s=prog.max_file_s,
                                        flush_interval_s=0.0)  # fmt: skip
        rec = recording.Recorder(cfg)
        unrecorded = 0
        for op in prog.ops:
            stopped = rec._stopped
            if op.kind in ("mavlink_in", "mavlink_out", "tracks_in"):
                getattr(rec, op.kind)(op.data)
                unrecorded += stopped
            elif op.kind == "log_line":
                rec.log_line(30, "fuzz", op.data.decode("utf-8", "replace"))
            elif op.kind == "health":
                rec.health({"x": op.data.hex(), "n": len(op.data)})
            elif op.kind == "tick":
                clock[0] += op.step_s
                rec.tick()
            elif op.kind == "full":
                disk.full = True
            else:
                disk.full = False
            _check_state(rec)
        rec.close()
        _check_state(rec, closed=True)
        assert rec.unrecorded_frames == unrecorded, (rec.unrecorded_frames, unrecorded)
    files = sorted(d.glob("companion-*.mcap"))
    for f in files:
        _valid(f)
    if files:
        _recover_damaged(files[len(files) // 2], prog, work, recover)


def _check_state(rec, closed: bool = False) -> None:
    st = rec.state()
    assert st["state"] in ("recording", "stopped") or (closed and st["state"] == "off"), st
    assert (st["state"] == "stopped") == rec._stopped and (rec._writer is None) == (closed or rec._stopped), st
    texts = [t for _, t in rec.events]
    # events is a bounded deque (8): the strict alternation holds on what it still holds
    for a, b in itertools.pairwise(texts):
        assert a.startswith("recording stopped: ") != b.startswith("recording stopped: "), texts
    if texts and len(texts) < 8:
        assert texts[0].startswith("recording stopped: "), texts
    assert rec.write_errors >= sum(t.startswith("recording stopped") for t in texts), (rec.write_errors, texts)


def _valid(path: Path) -> int:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, path
        return sum(1 for _ in reader.iter_messages(log_time_order=False))


def _recover_damaged(src: Path, prog: Program, work: Path, recover) -> None:
    data = bytearray(src.read_bytes())
    k = min(len(data) - 1, int(prog.at * len(data)))
    if prog.damage == "cut":
        data = data[:k]
    elif prog.damage == "flip":
        data[k] ^= 0xFF
    src.write_bytes(bytes(data))
    out = work / "out"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    dst = {"new": out / "r.mcap", "same": src, "symlink": out / "link.mcap", "hardlink": out / "hard.mcap"}[prog.alias]
    if prog.alias == "symlink":
        dst.symlink_to(src)
    elif prog.alias == "hardlink":
        os.link(src, dst)
    before = sorted(p.name for p in out.iterdir())
    try:
        n, _ = recover(src, dst)
    except shutil.SameFileError:
        assert prog.alias != "new", prog.alias
        assert sorted(p.name for p in out.iterdir()) == before  # nothing written
    else:
        assert prog.alias == "new", prog.alias
        assert _valid(dst) == n
        assert sorted(p.name for p in out.iterdir()) == ["r.mcap"]  # the temporary renamed, none left
    assert src.read_bytes() == bytes(data)  # the input, untouched


def fuzz_one(data: bytes) -> None:
    run_program(program_from_bytes(data))
