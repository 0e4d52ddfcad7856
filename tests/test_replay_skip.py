"""Replay of a tlog skips decoding the messages the service only counts (a message-id peek and the CRC), and
replays exactly as with every frame decoded: estimates, counters, what was found, what was bad."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import numpy as np
import pytest

from companion.adapters.mavlink_io import mavlink
from companion.onboard.config import load_config
from companion.onboard.service import CompanionService
from companion.record import replay_logs as replay
from companion.record.replay import Replayer

from .conftest import shared_data


def _replay(log: Path, monkeypatch, skip: bool) -> tuple:
    monkeypatch.setattr(CompanionService, "only_counts", lambda self: skip)
    seen: list[int] = []
    real = replay.skippable_frame

    def counting(*a):
        hit = real(*a)
        seen.append(hit is not None)
        return hit

    monkeypatch.setattr(replay, "skippable_frame", counting)
    res = Replayer(load_config(None), allow_slow_imu=True, progress=False).run(log)
    ests = [(t, np.asarray([e.lat_rad, e.lon_rad, e.alt_m, *e.vel_n_mps, *e.euler_rad]).tobytes())
            for t, e in res.estimates]  # fmt: skip
    svc = res.service
    return (ests, dict(res.inputs), dict(res.bad), dict(svc.counters), dict(svc.nav.counters), res.reference,
            res.truncated), sum(seen)  # fmt: skip


def test_skipping_replays_the_real_tlog_exactly(monkeypatch) -> None:
    """sitl_vtol.tlog (ArduPlane's telemetry: dozens of message types the service only counts)."""
    log = shared_data("mavlink", "sitl_vtol.tlog")
    fast, n_skipped = _replay(log, monkeypatch, True)
    slow, n_none = _replay(log, monkeypatch, False)
    assert n_none == 0 and n_skipped > 0.5 * sum(fast[1].values()), (n_skipped, sum(fast[1].values()))
    assert fast == slow


@pytest.mark.parametrize("seed", [0, 1])
def test_skipping_replays_a_damaged_tlog_exactly(seed: int, monkeypatch, tmp_path: Path) -> None:
    """Bytes flipped all over the log and the log cut short: the same frames are found bad, the same bytes
    unparsable, the same messages replayed, with and without skipping."""
    data = bytearray(shared_data("mavlink", "sitl_vtol.tlog").read_bytes())
    rng = np.random.default_rng(seed)
    for k in rng.integers(0, len(data), 400):
        data[k] ^= int(rng.integers(1, 256))
    log = tmp_path / "damaged.tlog"
    log.write_bytes(bytes(data[: len(data) - 7]))
    fast, _ = _replay(log, monkeypatch, True)
    slow, _ = _replay(log, monkeypatch, False)
    assert slow[2].get("bad_frames", 0) > 0  # the damage shows
    assert fast == slow


def test_a_frame_with_a_bad_crc_is_not_skipped() -> None:
    enc = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    frame = bytearray(enc.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0).pack(enc))
    ids = replay.skipped_ids(frozenset())
    assert replay.skippable_frame(bytes(frame), 0, len(frame), ids) == ("SYS_STATUS", 7)
    assert replay.skippable_frame(bytes(frame), 0, len(frame), frozenset()) is None  # an id we keep
    frame[12] ^= 0x01
    assert replay.skippable_frame(bytes(frame), 0, len(frame), ids) is None


def test_handled_names_every_message_type_handle_acts_on() -> None:
    """A type handle() compares against and HANDLED does not list would be skipped in replay, unseen."""
    names = set(re.findall(r'"([A-Z][A-Z0-9_]+)"', inspect.getsource(CompanionService.handle)))
    dialect = {cls.msgname for cls in mavlink.mavlink_map.values()}
    assert names & dialect, names
    assert (names & dialect) - CompanionService.HANDLED == set()


def _telemetry_tlog(path: Path, seconds: float) -> None:
    """A simulated flight's tlog (HEARTBEAT, RAW_IMU at 100 Hz, GPS_RAW_INT) with the telemetry an autopilot also
    sends (SYS_STATUS, VFR_HUD, ...), some of it from a second system (another vehicle on the link)."""
    import struct

    from sitl.mavlink_io import gps_raw_int, heartbeat, imu_message
    from sitl.scenarios import make_scenario, simulate

    sim = simulate(make_scenario("paper", duration_s=seconds), 0, camera=False)
    ours, other = (mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 2))
    with path.open("wb") as f:
        f.write(struct.pack(">Q", 0) + heartbeat(ours).pack(ours))
        for k, (t, kind, x) in enumerate(sim.events()):
            t_us = round(t * 1e6)
            m = imu_message(ours, "raw", t_us, x.dvel_b_mps / x.dt_s, x.dtheta_b_rad / x.dt_s) if kind == sim.IMU \
                else gps_raw_int(ours, t_us, x)  # fmt: skip
            f.write(struct.pack(">Q", t_us) + m.pack(ours))
            enc = other if k % 7 == 0 else ours
            for extra in (enc.vfr_hud_encode(11.0, 11.0, 90, 40, 50.0, 0.0), enc.sys_status_encode(
                    0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0)):  # fmt: skip
                f.write(struct.pack(">Q", t_us) + extra.pack(enc))


def test_skipping_replays_another_systems_telemetry_exactly(monkeypatch, tmp_path: Path) -> None:
    log = tmp_path / "telemetry.tlog"
    _telemetry_tlog(log, 20.0)
    fast, n_skipped = _replay(log, monkeypatch, True)
    slow, _ = _replay(log, monkeypatch, False)
    assert slow[3]["rx.other_system"] > 0 and n_skipped > 0
    assert fast == slow
