"""Shared pieces of the fuzz targets: a byte reader that turns any input into choices, adversarial value tables,
and a logging handler that formats every record (so a bad format string is found) and keeps the output quiet."""

from __future__ import annotations

import atexit
import contextlib
import functools
import logging
import math
import os
import shutil
import struct
import tempfile
from collections.abc import Iterator, Sequence
from typing import TypeVar

T = TypeVar("T")

FLOAT32_MAX = 3.4028234663852886e38
# Values that break arithmetic: signed zeros, denormals, NaN, infinities, the float32 extremes, and magnitudes
# around the adapters' plausibility limits (16 g, 30 rad/s).
ADVERSARIAL_FLOAT32 = (
    0.0, -0.0, 1.401298464324817e-45, -1.401298464324817e-45, 1.0, -1.0, 9.80665, -9.80665, 30.0, 30.001,
    157.0, 157.1, 1e3, -1e3, 1e6, 1e30, FLOAT32_MAX, -FLOAT32_MAX, math.nan, math.inf, -math.inf,
)  # fmt: skip
ADVERSARIAL_FLOAT64 = (
    *ADVERSARIAL_FLOAT32, 5e-324, 1e-300, 1e300, -1e300, 1.7976931348623157e308, -1.7976931348623157e308, 2.0**63,
)  # fmt: skip

INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}


def adversarial_ints(lo: int, hi: int) -> tuple[int, ...]:
    """The extremes of a range and the values next to zero and to them."""
    cand = (lo, lo + 1, -1, 0, 1, 2, hi // 2, hi - 1, hi)
    return tuple(dict.fromkeys(v for v in cand if lo <= v <= hi))


class Reader:
    """Choices from a byte string, libFuzzer's FuzzedDataProvider in miniature: every byte string is a valid
    input, an exhausted reader answers zeros (the first choice), so short inputs give short programs."""

    __slots__ = ("data", "pos")

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0

    @property
    def exhausted(self) -> bool:
        return self.pos >= len(self.data)

    def u8(self) -> int:
        p = self.pos
        if p >= len(self.data):
            return 0
        self.pos = p + 1
        return self.data[p]

    def take(self, n: int) -> bytes:
        b = self.data[self.pos : self.pos + n]
        self.pos += len(b)
        return b + bytes(n - len(b))

    def uint(self, nbytes: int) -> int:
        return int.from_bytes(self.take(nbytes), "little")

    def below(self, n: int) -> int:
        """0 ≤ value < n (n ≤ 2**16)."""
        if n <= 1:
            return 0
        return (self.u8() if n <= 256 else self.uint(2)) % n

    def choice(self, seq: Sequence[T]) -> T:
        return seq[self.below(len(seq))]

    def chance(self, numerator: int, denominator: int = 256) -> bool:
        """True with probability about numerator/denominator (denominator ≤ 256)."""
        return self.u8() * denominator < numerator * 256

    def int_in(self, lo: int, hi: int) -> int:
        span = hi - lo + 1
        nbytes = max(1, (span.bit_length() + 7) // 8)
        return lo + self.uint(nbytes) % span

    def float32(self) -> float:
        return struct.unpack("<f", self.take(4))[0]  # every bit pattern: NaN payloads, denormals, ±inf

    def float64(self) -> float:
        return struct.unpack("<d", self.take(8))[0]

    def blob(self, max_len: int) -> bytes:
        return self.take(self.below(max_len + 1))


class _FormattingHandler(logging.Handler):
    """Formats every record and drops it. No ``handleError``: a record that cannot be formatted raises at the
    logging call, so the fuzz run sees it instead of a line on stderr."""

    def emit(self, record: logging.LogRecord) -> None:
        self.format(record)


@contextlib.contextmanager
def quiet_logging(level: int = logging.INFO) -> Iterator[None]:
    """Route the ``companion`` loggers to :class:`_FormattingHandler` only, for the duration of a fuzz run."""
    handler = _FormattingHandler(level)
    lg = logging.getLogger("companion")
    saved = (lg.level, lg.propagate)
    lg.addHandler(handler)
    lg.setLevel(level)
    lg.propagate = False
    try:
        yield
    finally:
        lg.removeHandler(handler)
        lg.setLevel(saved[0])
        lg.propagate = saved[1]


def all_finite(*values) -> bool:
    """True when every number in the scalars and arrays given is finite."""
    import numpy as np

    for v in values:
        if v is None:
            continue
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            return False
    return True


@functools.cache
def scratch_dir(prefix: str) -> str:
    """A private temporary directory for one process's fuzz runs, in RAM where it can be (inputs write files at
    every step); removed at exit."""
    base = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None
    path = tempfile.mkdtemp(prefix=prefix, dir=base)
    atexit.register(shutil.rmtree, path, True)
    return path


def trim_observability(svc) -> None:
    """Keep only the recent end of a service's observability buffers (latency, clock offsets): a fork per input
    copies them, and after a warm-up they are long."""
    svc.clock.trim(8)
