"""Which IMU message the service takes: imu.message "auto" follows the autopilot's HEARTBEAT (PX4: HIGHRES_IMU,
ArduPilot: RAW_IMU) and then what arrives; a configured message that does not arrive while another does is a
warning naming both. Decided on recorded inputs only, so a replay decides alike."""

from __future__ import annotations

import logging
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from companion.adapters.mavlink_io import mavlink
from companion.onboard.config import load_config
from companion.onboard.service import CompanionService
from companion.record.replay import Replayer
from sitl.mavlink_io import gps_raw_int, heartbeat, imu_message
from sitl.scenarios import make_scenario, simulate

from .e2e_util import BIN
from .test_service import _Conn as _ServiceConn

KINDS = {"HIGHRES_IMU": "highres", "RAW_IMU": "raw", "SCALED_IMU": "scaled"}


class _Conn(_ServiceConn):
    def sent(self) -> list:
        p = mavlink.MAVLink(None)
        return p.parse_buffer(bytes(self.sink.buf)) or []


@pytest.fixture(scope="module")
def sim():
    return simulate(make_scenario("paper", duration_s=30.0), 3, camera=False)


def _frames(sim, imu: tuple[str, ...], autopilot: str | None, until_s: float = 30.0) -> list[tuple[int, bytes]]:
    """(time µs, frame) of a flight: HEARTBEAT of ``autopilot`` (None: none) at 1 Hz, each IMU message of ``imu``
    at every sample, GPS_RAW_INT at its rate."""
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out, next_hb = [], 0.0
    for t, kind, x in sim.events():
        if t > until_s:
            break
        t_us = round(t * 1e6)
        if autopilot is not None and t >= next_hb:
            out.append((t_us, heartbeat(enc, autopilot).pack(enc)))
            next_hb += 1.0
        if kind == sim.IMU:
            for name in imu:
                m = imu_message(enc, KINDS[name], t_us, x.dvel_b_mps / x.dt_s, x.dtheta_b_rad / x.dt_s)
                out.append((t_us, m.pack(enc)))
        else:
            out.append((t_us, gps_raw_int(enc, t_us, x).pack(enc)))
    return out


def _feed(svc: CompanionService, frames: list[tuple[int, bytes]]) -> None:
    parser = mavlink.MAVLink(None)
    for t_us, b in frames:
        for msg in parser.parse_buffer(b) or []:
            svc.handle(msg, t_us * 1e-6)


def _service(message: str | None = None) -> tuple[CompanionService, _Conn]:
    cfg = load_config(None)
    cfg.filter.vision.enabled = False
    cfg.zenoh.enabled = False
    if message is not None:
        cfg.imu.message = message
    conn = _Conn()
    return CompanionService(cfg, conn), conn


def _interval_requests(conn: _Conn) -> list[int]:
    return [
        round(m.param1)
        for m in conn.sent()
        if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    ]


def test_default_config_takes_highres_imu_from_a_px4_heartbeat(sim) -> None:
    """The default configuration with a PX4 autopilot: HIGHRES_IMU is taken and asked for, and the flight aligns."""
    assert load_config(None).imu.message == "auto"
    svc, conn = _service()
    _feed(svc, _frames(sim, ("HIGHRES_IMU",), "px4"))
    h = svc.health()
    assert h["imu_message"] == {"name": "HIGHRES_IMU", "chosen_by": "heartbeat"}
    assert svc.nav.counters["imu.received"] > 2500 and svc.nav.initialized
    assert _interval_requests(conn)[0] == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
    assert mavlink.MAVLINK_MSG_ID_RAW_IMU not in _interval_requests(conn)
    est = svc.nav.estimate()
    truth = sim.truth.state([svc.nav.filter.time_s]).euler_rad[0]
    assert np.degrees(abs(est.euler_rad[0] - truth[0])) < 2.0


def test_ardupilot_heartbeat_keeps_raw_imu_beside_scaled_imu2(sim) -> None:
    """ArduPilot streams RAW_IMU and SCALED_IMU2/3 together: RAW_IMU stays, nothing is switched or warned."""
    svc, conn = _service()
    _feed(svc, _frames(sim, ("RAW_IMU", "SCALED_IMU"), "ardupilot", until_s=10.0))
    assert svc.health()["imu_message"] == {"name": "RAW_IMU", "chosen_by": "heartbeat"}
    assert svc.counters["imu.message_changes"] == 0 and svc.counters["imu.configured_absent"] == 0
    assert svc.nav.counters["imu.received"] > 900
    assert _interval_requests(conn)[0] == mavlink.MAVLINK_MSG_ID_RAW_IMU


def test_auto_without_heartbeat_takes_the_imu_that_arrives(sim) -> None:
    """No autopilot HEARTBEAT (a log without one): after 3 s of HIGHRES_IMU sensor time and no RAW_IMU, auto
    takes HIGHRES_IMU."""
    svc, _ = _service()
    _feed(svc, _frames(sim, ("HIGHRES_IMU",), None))
    assert svc.health()["imu_message"] == {"name": "HIGHRES_IMU", "chosen_by": "arrival"}
    assert svc.counters["imu.message_changes"] == 1
    assert svc.nav.counters["imu.received"] > 2500 and svc.nav.initialized


def test_configured_imu_absent_while_another_arrives_is_a_warning(sim, caplog) -> None:
    """imu.message = "RAW_IMU" named explicitly against a PX4 stream: kept, and one WARNING (log and STATUSTEXT)
    naming both messages; the health counter says so."""
    svc, conn = _service("RAW_IMU")
    with caplog.at_level(logging.WARNING, logger="companion.onboard.service"):
        _feed(svc, _frames(sim, ("HIGHRES_IMU",), "px4", until_s=10.0))
    assert svc.health()["imu_message"] == {"name": "RAW_IMU", "chosen_by": "config"}
    assert svc.nav.counters["imu.received"] == 0
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "RAW_IMU" in warnings[0] and "HIGHRES_IMU" in warnings[0], warnings
    texts = [m.text for m in conn.sent() if m.get_type() == "STATUSTEXT"]
    warned = [t for t in texts if "RAW_IMU" in t and "HIGHRES_IMU" in t]
    assert len(warned) == 1, texts
    assert svc.counters["imu.configured_absent"] == 1
    status = svc.systemd_state(0.0)[2]  # host time: the replay-style feed sets no arrival clock
    assert "waiting for RAW_IMU (HIGHRES_IMU arrives instead: see imu.message)" in status, status


def test_replay_of_a_px4_tlog_with_the_default_config(sim, tmp_path: Path) -> None:
    """A PX4 tlog (HEARTBEAT, HIGHRES_IMU, no RAW_IMU) replays with no option: the message comes from the log."""
    tlog = tmp_path / "px4.tlog"
    with tlog.open("wb") as f:
        for t_us, b in _frames(sim, ("HIGHRES_IMU",), "px4"):
            f.write(struct.pack(">Q", t_us) + b)
    res = Replayer(load_config(None), progress=False).run(tlog)
    assert res.service.ingest.message == "HIGHRES_IMU"
    assert res.imu.n == len([1 for t, k, _ in sim.events() if k == sim.IMU and t <= 30.0])
    assert res.estimates and res.service.nav.initialized


def test_a_stall_of_our_imu_is_not_a_wrong_choice(sim) -> None:
    """RAW_IMU arrives, then stops while SCALED_IMU goes on: a stall (STATUS=, health), not a switch or warning."""
    svc, _ = _service()
    both = _frames(sim, ("RAW_IMU", "SCALED_IMU"), "ardupilot", until_s=5.0)
    rest = [f for f in _frames(sim, ("SCALED_IMU",), "ardupilot", until_s=12.0) if f[0] > 5_000_000]
    _feed(svc, both + rest)
    assert svc.ingest.message == "RAW_IMU" and svc.counters["imu.message_changes"] == 0


def test_replay_with_an_unknown_imu_message_is_one_line(tmp_path: Path) -> None:
    """`companion replay --imu-message NOPE`: refused with one line naming the choices (was a traceback)."""
    log = tmp_path / "x.tlog"
    log.write_bytes(b"x")
    r = subprocess.run([str(BIN / "companion"), "replay", str(log), "--quiet", "--imu-message", "NOPE"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "'imu.message' must be auto or one of RAW_IMU" in r.stderr and "NOPE" in r.stderr, r.stderr


def test_one_imu_message_with_a_corrupt_time_is_no_stream(sim) -> None:
    """A single HIGHRES_IMU stamped an hour ahead (corrupt) before any RAW_IMU: no switch, no warning."""
    svc, _ = _service()
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    odd = [(0, imu_message(enc, "highres", 0, [0, 0, -9.8], [0, 0, 0]).pack(enc)),
           (1, imu_message(enc, "highres", 3_600_000_000, [0, 0, -9.8], [0, 0, 0]).pack(enc))]  # fmt: skip
    _feed(svc, odd + _frames(sim, ("RAW_IMU",), None, until_s=5.0))
    assert svc.ingest.message == "RAW_IMU" and svc.counters["imu.message_changes"] == 0
    assert svc.nav.counters["imu.received"] > 400
