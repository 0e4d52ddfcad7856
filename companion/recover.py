"""`companion recover FILE [OUT]`: rewrite the readable part of a recording cut short (SIGKILL, power loss).

A killed writer leaves no summary or footer, and possibly a half-written last chunk. The data section is read
record by record (chunks decompressed as they come) until the first record that cannot be read; every schema,
channel, metadata and message before it is written to a new, valid MCAP.
"""

from __future__ import annotations

import sys
from pathlib import Path


def recover(src: Path, dst: Path) -> tuple[int, str]:
    """Returns (messages saved, why reading stopped)."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    saved = 0
    stop = "end of file"
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    pending_channels: dict[int, Channel] = {}
    with src.open("rb") as f, dst.open("wb") as out:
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
