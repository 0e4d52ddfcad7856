"""The live-camera time mapping: offset file read at most once a second, stale and missing files handled."""

from __future__ import annotations

import json
from pathlib import Path

from companion.camera.timemap import TimeMap

S = 1_000_000_000


class Clock:
    def __init__(self, t_ns: int = 1000 * S) -> None:
        self.t = t_ns

    def __call__(self) -> int:
        return self.t


def write(p: Path, offset_ns: int, updated_mono_ns: int, source: str = "TIMESYNC") -> None:
    p.write_text(json.dumps({"offset_ns": offset_ns, "updated_mono_ns": updated_mono_ns, "source": source}))


def test_no_file_means_no_time(tmp_path: Path) -> None:
    tm = TimeMap(tmp_path / "time_offset.json", clock=Clock())
    assert tm.to_time_usec(5 * S) is None and tm.state() == "none" and tm.read_errors == 0


def test_mapping_reread_at_most_once_a_second_then_stale_then_kept(tmp_path: Path) -> None:
    p, clock = tmp_path / "time_offset.json", Clock()
    write(p, -900 * S, clock.t)
    tm = TimeMap(p, max_age_s=10.0, clock=clock)
    assert tm.to_time_usec(1000 * S + 123_456) == 100 * 1_000_000 + 123  # autopilot = mono + offset, in µs
    assert tm.state() == "fresh" and tm.offset is not None and tm.offset.source == "TIMESYNC"
    write(p, -800 * S, clock.t)
    clock.t += S // 2
    assert tm.to_time_usec(1000 * S) == 100 * 1_000_000  # not re-read within the second
    clock.t += S // 2
    assert tm.to_time_usec(1000 * S) == 200 * 1_000_000
    clock.t += 11 * S  # the service stopped updating it
    assert tm.state() == "stale" and tm.to_time_usec(1000 * S) == 200 * 1_000_000  # still used
    p.unlink()
    clock.t += S
    assert tm.to_time_usec(1000 * S) == 200 * 1_000_000 and tm.state() == "stale"
    write(p, -800 * S, clock.t, "SYSTEM_TIME")
    clock.t += S
    assert tm.state() == "fresh" and tm.offset.source == "SYSTEM_TIME"


def test_malformed_file_is_counted_and_the_last_mapping_kept(tmp_path: Path) -> None:
    p, clock = tmp_path / "time_offset.json", Clock()
    write(p, 5 * S, clock.t)
    tm = TimeMap(p, clock=clock)
    assert tm.to_time_usec(0) == 5_000_000
    for text in ('{"offset_ns": 1', '{"offset_ns": 1.5, "updated_mono_ns": 2}', "[]", '{"updated_mono_ns": 1}'):
        p.write_text(text)
        clock.t += S
        assert tm.to_time_usec(0) == 5_000_000
    assert tm.read_errors == 4
