"""End to end over real MAVLink: companion-sitl and companion run as separate processes on loopback.

The paper scenario on the GPS/INS path at 6× real time; estimates must arrive at their configured rates and
score within the bounds against the simulator's truth, while the service survives injected bad input.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from .e2e_util import BIN, free_port, process, pty_pair

FAULTS = [
    "garbage:25:1",
    "crc:27:1",
    "absurd_imu:29",
    "gps_nofix:31:3",
    "duplicate:35:1",
    "reorder:37:1",
    "time_jump:56",
]


def _fly(
    tmp: Path,
    sitl_link: str,
    comp_link: str,
    duration: float,
    faults: list[str],
    tcp: bool = False,
    sim_args: tuple[str, ...] = (),
    imu_profile: str | None = "paper-raw-imu",  # the paper's IMU through RAW_IMU, as the simulator flies it
) -> tuple:
    score, health = tmp / "score.json", tmp / "health.json"
    comp = [
        str(BIN / "companion"),
        "run",
        "--link",
        comp_link,
        "--health-file",
        str(health),
        "--no-zenoh",
        "--record-dir",
        str(tmp / "rec"),
        *(("--imu-profile", imu_profile) if imu_profile else ()),
    ]
    sim = [
        str(BIN / "companion-sitl"),
        "--scenario",
        "paper",
        "--link",
        sitl_link,
        "--speedup",
        "6",
        "--duration",
        str(duration),
        "--score",
        str(score),
        "--seed",
        "3",
    ]
    for f in faults:
        sim += ["--fault", f]
    sim += sim_args
    first, second = (sim, comp) if tcp else (comp, sim)  # the listening side starts first
    with process(first, tmp / "first.log") as p1:
        time.sleep(1.5)
        with process(second, tmp / "second.log") as p2:
            sim_proc = p2 if first is comp else p1
            sim_proc.wait(timeout=duration / 6 + 60)
            assert sim_proc.returncode == 0, (tmp / "first.log").read_text()[-2000:]
        p1_log = tmp / "first.log"
    assert p1.returncode in (0, None) or p1.returncode == 0, p1_log.read_text()[-2000:]
    s = json.loads(score.read_text())
    h = json.loads(health.read_text())
    for log in (tmp / "first.log", tmp / "second.log"):
        assert "Traceback" not in log.read_text(), log.read_text()[-3000:]
    return s, h


def _check_estimates(s: dict) -> None:
    assert s["rates_hz"]["ATTITUDE"] == pytest.approx(50.0, rel=0.05)
    assert s["rates_hz"]["VISION_POSITION_ESTIMATE"] == pytest.approx(30.0, rel=0.05)
    assert s["attitude"]["roll_rms_deg"] <= 0.5
    assert s["attitude"]["pitch_rms_deg"] <= 0.5
    assert s["velocity_rms_mps"] <= 0.2


@pytest.mark.live
def test_udp_with_bad_input(tmp_path: Path) -> None:
    port = free_port()
    s, h = _fly(tmp_path, f"udpout:127.0.0.1:{port}", f"udpin:127.0.0.1:{port}", 60.0, FAULTS)
    _check_estimates(s)
    svc, nav = h["service"], h["navigator"]
    injected = {f["kind"]: f["injected"] for f in s["faults"]}
    print(f"\nbad CRC {svc.get('mavlink.bad_crc')}, bad data {svc.get('mavlink.bad_data')}; injected {injected}")
    assert injected["crc"] >= 1 and injected["garbage"] >= 1
    # CRC-corrupted frames are counted apart from random bytes (which may, rarely, also frame as a bad CRC)
    assert svc["mavlink.bad_crc"] >= injected["crc"], (svc.get("mavlink.bad_crc"), injected)
    assert svc["mavlink.bad_data"] >= 1, (svc.get("mavlink.bad_data"), injected)  # the random bytes
    assert svc["imu.absurd"] >= 1
    assert svc["gps.no_3d_fix"] >= 2
    assert nav["imu.duplicate"] > 0 and nav["imu.out_of_order"] > 0
    assert nav["imu.time_backward"] == 1 and h["reset_counter"] == 1 and nav["filter.initialized"] == 2


@pytest.mark.live
def test_px4_style_flight_with_the_default_config(tmp_path: Path) -> None:
    """PX4 streams HIGHRES_IMU and no RAW_IMU: with the default configuration and no option the service takes
    HIGHRES_IMU from the PX4 HEARTBEAT, asks for it at 100 Hz, and navigates (the IMU profile aside: like every
    flight here, the filter assumes the paper's IMU that the simulator flies)."""
    port = free_port()
    s, h = _fly(tmp_path, f"udpout:127.0.0.1:{port}", f"udpin:127.0.0.1:{port}", 40.0, [],
                sim_args=("--imu-msg", "highres", "--autopilot", "px4"))  # fmt: skip
    assert h["imu_message"] == {"name": "HIGHRES_IMU", "chosen_by": "heartbeat"}, h.get("imu_message")
    assert s["imu"]["message"] == "HIGHRES_IMU" and s["imu"]["rate_hz"] == pytest.approx(100.0)
    assert h["service"]["rx.HIGHRES_IMU"] > 3000 and "rx.RAW_IMU" not in h["service"]
    assert h["service"].get("imu.configured_absent", 0) == 0 and h["service"].get("imu.message_changes") == 1
    _check_estimates(s)


@pytest.mark.live
def test_tcp(tmp_path: Path) -> None:
    port = free_port(socket_kind_tcp())
    s, _ = _fly(tmp_path, f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}", 40.0, [], tcp=True)
    _check_estimates(s)


@pytest.mark.live
def test_serial_pty_921600(tmp_path: Path) -> None:
    with pty_pair() as (a, b):
        s, _ = _fly(tmp_path, f"{a}", f"{b}", 40.0, [])
    _check_estimates(s)


def socket_kind_tcp() -> int:
    import socket

    return socket.SOCK_STREAM
