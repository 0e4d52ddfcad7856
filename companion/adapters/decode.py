"""What every protobuf decoder of ours shares: the error that says a message must be dropped (its ``reason`` a
counter name, counted by the caller), and parsing with the schema-version check."""

from __future__ import annotations

from typing import Any


class DecodeError(ValueError):
    """A message that must be dropped; ``reason`` is a counter name."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def parse_versioned(cls: Any, payload: bytes, version: int, error: type[DecodeError]) -> Any:
    """``cls`` (a protobuf message type with a ``version`` field) parsed from ``payload``, or ``error("decode")``
    for bytes that are not one, ``error("version")`` for another schema version."""
    try:
        m = cls.FromString(payload)
    except Exception:  # protobuf raises DecodeError and a few others on garbage
        raise error("decode") from None
    if m.version != version:
        raise error("version")
    return m
