"""`companion recover FILE [OUT]`: rewrite the readable part of a recording cut short (SIGKILL, power loss).

A killed writer leaves no summary or footer, and possibly a half-written last chunk. The data section is read
record by record (chunks decompressed as they come) until the first record that cannot be read; every schema,
channel, metadata and message before it is written to a new, valid MCAP: into a temporary file beside OUT,
renamed over OUT once complete. OUT may not be FILE itself (by inode: a symbolic or hard link to it is refused).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from pathlib import Path


def same_file(a: Path, b: Path) -> bool:
    """Whether two paths name one file (the same inode: through symbolic and hard links alike); False when
    either does not exist."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def recover(src: Path, dst: Path) -> tuple[int, str]:
    """Returns (messages saved, why reading stopped). Raises :class:`shutil.SameFileError` (an OSError) when
    ``dst`` is ``src``; ``dst`` is replaced only once the new file is complete."""
    if same_file(src, dst):
        raise shutil.SameFileError(f"{dst} is {src} itself; give another output")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    tmp = Path(tmp_name)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 otherwise: what open(dst, "wb") would have made
        with os.fdopen(fd, "wb") as out:
            result = _copy(src, out)
        os.replace(tmp, dst)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return result


def _copy(src: Path, out) -> tuple[int, str]:
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    saved = 0
    stop = "end of file"
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    pending_channels: dict[int, Channel] = {}
    with src.open("rb") as f:
        w = Writer(out)
        w.start(profile="", library="companion recover")
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Schema):
                    if rec.id not in schema_map:
                        schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    pending_channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, rec.metadata)
                elif isinstance(rec, Message):
                    cid = channel_map.get(rec.channel_id)
                    if cid is None:
                        ch = pending_channels.get(rec.channel_id)
                        if ch is None:
                            continue  # a message whose channel record was lost
                        cid = w.register_channel(ch.topic, ch.message_encoding, schema_map.get(ch.schema_id, 0),
                                                 dict(ch.metadata))  # fmt: skip
                        channel_map[rec.channel_id] = cid
                    w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    saved += 1
        except Exception as e:  # the truncated tail: anything the reader cannot parse ends the copy
            stop = f"{type(e).__name__} after {saved} messages"
        w.finish()
    return saved, stop


def run_recover(args) -> int:
    src = Path(args.file)
    if not src.is_file():
        print(f"companion: error: {src}: no such file", file=sys.stderr)
        return 2
    dst = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    try:
        n, why = recover(src, dst)
    except OSError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    print(f"recovered {n} messages from {src} into {dst} (stopped at: {why})")
    return 0 if n > 0 else 1
