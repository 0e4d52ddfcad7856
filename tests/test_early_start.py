"""`companion run`'s start: the link open and HEARTBEAT sent while the navigation core loads on a thread; the frames
that arrive meanwhile held (bounded, the oldest dropped and counted) and handed to the service in order with their
receive times, so that a recording of the flight still replays bit for bit."""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from companion.adapters.mavlink_io import mavlink
from companion.onboard.config import load_config
from companion.onboard.daemon import hand_over
from companion.onboard.early import CoreLoader, EarlyLink, wait_for_core
from companion.onboard.health import Svc

from .e2e_util import BIN, SERVICE_READY_LINE, free_port, process, sitl_cmd, wait_for_line


class _Conn:
    """A link without a descriptor: ``recv_msg`` hands out ``frames`` (an exception is raised), then None."""

    def __init__(self, frames=()) -> None:
        self.sent: list = []
        self.frames = list(frames)
        self.mav = mavlink.MAVLink(self, srcSystem=1, srcComponent=197)

    def write(self, b: bytes) -> None:
        self.sent.append(b)

    def recv_msg(self):
        if not self.frames:
            return None
        f = self.frames.pop(0)
        if isinstance(f, Exception):
            raise f
        return f


def _hb(seq: int):
    m = mavlink.MAVLink_heartbeat_message(2, 3, 0, seq, 4, 3)
    return m


def _clock(times: list[float]):
    it = iter(times)
    return lambda: next(it)


@pytest.mark.parametrize("autopilot, imu", [(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAVLINK_MSG_ID_RAW_IMU),
                                             (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU)])
def test_the_autopilots_first_heartbeat_asks_for_our_streams(autopilot: int, imu: int) -> None:
    """Held frames are only worth the rate they come at: at the autopilot's first HEARTBEAT the early link asks for
    our IMU message (the autopilot's flavour) and GPS at the configured rates, once, under the vehicle's id; a
    HEARTBEAT of another component or of no autopilot asks nothing."""
    cfg = load_config(None)
    conn = _Conn()
    early = EarlyLink(cfg, conn)
    gimbal = mavlink.MAVLink_heartbeat_message(26, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    gimbal._header.srcComponent = 154
    early.take(gimbal, 1.0)
    assert not conn.sent
    hb = mavlink.MAVLink_heartbeat_message(1, autopilot, 0, 0, 4, 3)
    hb._header.srcSystem, hb._header.srcComponent = 7, 1
    early.take(hb, 2.0)
    early.take(hb, 3.0)
    sent = [mavlink.MAVLink(None).decode(bytearray(b)) for b in conn.sent]
    asks = {(m.param1, m.param2) for m in sent if m.get_type() == "COMMAND_LONG"
            and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}  # fmt: skip
    assert asks == {(imu, 1e6 / cfg.imu.rate_hz), (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 1e6 / cfg.gps.rate_hz)}
    assert all(m.target_system == 7 and m.get_srcSystem() == 7 for m in sent if m.get_type() == "COMMAND_LONG")
    assert early.counters[Svc.STARTUP_TX_STREAM_REQUEST] == 1 and len(early.held) == 3


def test_frames_are_held_in_order_with_their_receive_times() -> None:
    frames = [_hb(1), ValueError("corrupt"), _hb(2), _hb(3)]
    early = EarlyLink(load_config(None), _Conn(frames), clock=_clock([10.0, 10.5, 11.0]))
    early.read(0.0)
    assert [(m.custom_mode, t) for m, t in early.held] == [(1, 10.0), (2, 10.5), (3, 11.0)]
    assert early.counters[Svc.MAVLINK_PARSE_ERROR] == 1 and early.counters["startup.dropped"] == 0


def test_the_hold_is_bounded_and_drops_the_oldest_counted() -> None:
    early = EarlyLink(load_config(None), _Conn(), max_held=3)
    for k in range(5):
        early.take(_hb(k), float(k))
    assert [m.custom_mode for m, _ in early.held] == [2, 3, 4]
    assert early.counters["startup.dropped"] == 2


def test_a_signed_autopilot_link_holds_nothing_unverified() -> None:
    cfg = load_config(None)
    cfg.signing.enabled = cfg.signing.autopilot = True
    early = EarlyLink(cfg, _Conn())
    early.take(_hb(1), 1.0)
    assert len(early.held) == 0 and early.counters["startup.unverified"] == 1


def test_the_hand_over_feeds_the_service_in_order_with_the_receive_times() -> None:
    class Svc_:
        def __init__(self) -> None:
            self.counters: Counter[str] = Counter()
            self.got: list = []

        def handle(self, msg, now_s=None) -> None:
            self.got.append((msg.custom_mode, now_s))

    early = EarlyLink(load_config(None), _Conn())
    for k in range(3):
        early.take(_hb(k), 5.0 + k)
    early.counters[Svc.MAVLINK_PARSE_ERROR] += 2
    svc = Svc_()
    hand_over(svc, early)
    assert svc.got == [(0, 5.0), (1, 6.0), (2, 7.0)]
    assert svc.counters == Counter({"startup.held": 3, Svc.MAVLINK_PARSE_ERROR: 2})
    assert not early.held


def test_heartbeat_before_the_loader_starts_and_while_it_runs() -> None:
    cfg = load_config(None)
    cfg.outputs.heartbeat_hz = 50.0
    conn = _Conn()
    release = threading.Event()
    order: list[str] = []

    class Loader(CoreLoader):
        def run(self) -> None:
            order.append(f"loader after {len(conn.sent)} heartbeats")
            release.wait(5.0)

    early = EarlyLink(cfg, conn)
    threading.Timer(0.3, release.set).start()
    assert wait_for_core(early, Loader(()), threading.Event()) is True
    assert order == ["loader after 1 heartbeats"]
    hb = [mavlink.MAVLink(None).decode(bytearray(b)) for b in conn.sent]
    assert len(hb) >= 5 and all(m.get_type() == "HEARTBEAT" and m.system_status == mavlink.MAV_STATE_BOOT
                                for m in hb)  # fmt: skip


def test_a_loader_error_is_raised_and_a_stop_waits_for_the_loader() -> None:
    early = EarlyLink(load_config(None), _Conn())
    with pytest.raises(ModuleNotFoundError):
        wait_for_core(early, CoreLoader(("companion.no_such_module",)), threading.Event())
    stop = threading.Event()
    stop.set()
    loader = CoreLoader(("json",))
    assert wait_for_core(EarlyLink(load_config(None), _Conn()), loader, stop) is False
    assert not loader.is_alive()


@pytest.mark.live
def test_inputs_before_the_core_is_ready_are_recorded_and_replay_bit_for_bit(tmp_path: Path) -> None:
    """The simulator streams from the moment `companion run` is started: the frames that arrive while the core loads
    are held, handed over, recorded, and the replay of the recording reproduces every output."""
    from companion.onboard.recording_channels import recorded_outputs
    from companion.record.replay import Replayer

    port = free_port()
    comp = [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{port}", "--no-zenoh",
            "--record-dir", str(tmp_path / "rec"), "--health-file", str(tmp_path / "health.json")]  # fmt: skip
    with process(comp, tmp_path / "comp.log") as cp:
        time.sleep(0.3)  # the link is open well before the core (HEARTBEAT first, then the core's imports)
        with process(sitl_cmd("--link", f"udpout:127.0.0.1:{port}", "--speedup", "4", "--duration", "200",
                              "--seed", "5"), tmp_path / "sitl.log"):  # fmt: skip
            wait_for_line(tmp_path / "comp.log", SERVICE_READY_LINE, cp, timeout_s=120)
            time.sleep(3.0)  # and some flight after the hand-over
        time.sleep(0.5)
    health = json.loads((tmp_path / "health.json").read_text())
    counters = health.get("counters", health)
    held = next((v for k, v in _flat(counters) if k.endswith("startup.held")), 0)
    assert held > 0, (tmp_path / "comp.log").read_text()[-2000:]
    rec = next((tmp_path / "rec").glob("*.mcap"))
    live = list(recorded_outputs(rec))
    assert len(live) > 100
    Replayer(load_config(None), progress=False, out_mcap=tmp_path / "replay.mcap").run(rec)
    assert list(recorded_outputs(tmp_path / "replay.mcap")) == live


def _flat(d, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v
