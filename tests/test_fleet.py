"""The fleet over Zenoh: the estimate/health messages, the publisher, the viewer's state, and end to end two
simulated vehicles with their companions, one `companion router` and the `companion fleet` viewer on loopback."""

from __future__ import annotations

import contextlib
import json
import math
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from companion.ground.fleet import (
    ESTIMATE_PATTERN,
    HEALTH_PATTERN,
    FleetDecodeError,
    FleetState,
    HealthSummary,
    NavEstimate,
    decode_estimate,
    decode_health,
    estimate_message,
    format_table,
)
from companion.nav.navigator import Estimate, Navigator
from companion.nav.rotation import euler_to_dcm
from companion.nav.types import NavState
from companion.onboard.config import ConfigError, load_config
from companion.onboard.fleet_publisher import FleetPublisher
from companion.onboard.service import CompanionService

from .e2e_util import BIN, free_port, process, sitl_cmd


def _estimate(t: float = 12.5) -> Estimate:
    eul = np.radians([2.0, -3.0, 95.0])
    return Estimate(
        t,
        math.radians(30.001),
        math.radians(114.002),
        51.5,
        np.array([-1.0, 10.9, 0.2]),
        euler_to_dcm(*eul),
        eul,
        np.zeros(3),
        np.array([0.7, 0.8, 0.5]),
        np.array([0.05, 0.06, 0.07]),
        np.radians([0.1, 0.12, 1.5]),
        np.zeros(3),
        np.zeros(3),
        3,
    )


# -- encoding ------------------------------------------------------------------------------------------------
def test_estimate_roundtrip() -> None:
    payload = estimate_message(
        "uav7", 42, _estimate(), healthy=True, vision_enabled=True, vision_active=True, reset_counter=3
    ).SerializeToString()
    assert len(payload) < 300  # a modest message for a radio link
    m = decode_estimate(payload)
    assert (m.vehicle, m.seq, m.version, m.time_usec, m.reset_counter) == ("uav7", 42, 1, 12_500_000, 3)
    assert m.initialized and m.healthy and m.vision_enabled and m.vision_active
    assert (m.lat_deg, m.lon_deg, m.alt_m) == pytest.approx((30.001, 114.002, 51.5), abs=1e-12)
    assert (m.vel_n_mps, m.vel_e_mps, m.vel_d_mps) == (-1.0, 10.9, 0.2)
    assert np.degrees([m.roll_rad, m.pitch_rad, m.yaw_rad]) == pytest.approx([2.0, -3.0, 95.0])
    assert np.degrees([m.sd_roll_rad, m.sd_pitch_rad, m.sd_yaw_rad]) == pytest.approx([0.1, 0.12, 1.5])
    assert (m.sd_pos_n_m, m.sd_pos_e_m, m.sd_pos_d_m) == (0.7, 0.8, 0.5)
    assert (m.sd_vel_n_mps, m.sd_vel_e_mps, m.sd_vel_d_mps) == (0.05, 0.06, 0.07)


def test_uninitialized_estimate_has_no_numbers() -> None:
    m = decode_estimate(
        estimate_message("uav1", 1, None, healthy=False, vision_enabled=False, vision_active=False).SerializeToString()
    )
    assert not m.initialized and m.time_usec == 0 and m.vehicle == "uav1"
    state = FleetState()
    state.on_estimate(m.SerializeToString(), now=0.0)
    (row,) = state.rows(now=0.5)
    assert row["state"] == "waiting" and row["lat_deg"] is None and row["yaw_deg"] is None
    json.dumps(row)  # plain data


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xff\xff\xff", "decode"),
        (NavEstimate(version=2, vehicle="a").SerializeToString(), "version"),
        (NavEstimate(version=1).SerializeToString(), "no_vehicle"),
        (NavEstimate(version=1, vehicle="a", initialized=True, yaw_rad=math.nan).SerializeToString(), "nan"),
        (NavEstimate(version=1, vehicle="a", initialized=True, lat_deg=91.0).SerializeToString(), "range"),
    ],
)
def test_decode_rejects(payload: bytes, reason: str) -> None:
    with pytest.raises(FleetDecodeError) as e:
        decode_estimate(payload)
    assert e.value.reason == reason
    state = FleetState()
    state.on_estimate(payload, now=0.0)
    assert state.rows(now=0.0) == [] and state.bad[f"estimate.{reason}"] == 1


def test_health_roundtrip_and_rejects() -> None:
    h = HealthSummary(version=1, vehicle="b", seq=5, imu_rate_hz=100.0, gps_fused=12, system_id=2, link_up=True)
    m = decode_health(h.SerializeToString())
    assert (m.vehicle, m.seq, m.imu_rate_hz, m.gps_fused, m.system_id) == ("b", 5, 100.0, 12, 2)
    with pytest.raises(FleetDecodeError):
        decode_health(HealthSummary(version=9, vehicle="b").SerializeToString())


# -- the viewer's state --------------------------------------------------------------------------------------
def test_silent_vehicle_goes_stale_then_is_forgotten() -> None:
    state = FleetState(stale_after_s=3.0, forget_after_s=60.0)

    def est(vehicle: str, seq: int) -> bytes:
        m = estimate_message(vehicle, seq, _estimate(), healthy=True, vision_enabled=True, vision_active=False)
        return m.SerializeToString()

    for seq, t in ((1, 0.0), (2, 0.5), (5, 1.0)):  # 3 and 4 lost on the way
        state.on_estimate(est("a", seq), now=t)
    state.on_estimate(est("b", 1), now=0.0)
    state.on_health(HealthSummary(version=1, vehicle="b", link_up=True, autopilot_heard=True).SerializeToString(), 5)
    rows = {r["vehicle"]: r for r in state.rows(now=5.0)}
    a, b = rows["a"], rows["b"]
    assert a["stale"] and a["state"] == "STALE" and a["lost"] == 2 and a["age_s"] == pytest.approx(4.0)
    assert a["lat_deg"] == pytest.approx(30.001) and a["speed_mps"] == pytest.approx(math.hypot(1.0, 10.9))
    assert a["yaw_deg"] == pytest.approx(95.0) and a["sd_yaw_deg"] == pytest.approx(1.5)
    assert a["state"] == "STALE" and a["course_deg"] == pytest.approx(math.degrees(math.atan2(10.9, -1.0)))
    assert not b["stale"] and b["state"] == "active"  # heard (health) 0 s ago; σ yaw 1.5° < 5°
    table = format_table(state.rows(now=5.0), "hdr")
    lines = table.splitlines()
    assert lines[0] == "hdr" and "VEHICLE" in lines[1] and "STALE" in lines[2] and "active" in lines[3]
    assert "30.001000" in lines[2] and "95.0°" in lines[2]
    # A restarted companion counts from 1 again: no bogus loss.
    state.on_estimate(est("a", 1), now=6.0)
    assert {r["vehicle"]: r for r in state.rows(now=6.0)}["a"]["lost"] == 2
    assert [r["vehicle"] for r in state.rows(now=66.5)] == []  # both silent > 60 s: forgotten


def test_fleet_config_keys(tmp_path: Path) -> None:
    assert load_config(None).fleet.estimate_hz == 2.0
    p = tmp_path / "c.toml"
    for text, key in (
        ("[fleet]\nestimate_hz = 0\n", "'fleet.estimate_hz'"),
        ("[fleet]\nhealth_hz = 50\n", "'fleet.health_hz'"),
        ("[fleet]\nrate = 1\n", "'fleet.rate'"),
    ):
        p.write_text(text)
        with pytest.raises(ConfigError, match=key):
            load_config(p)
    p.write_text("[fleet]\nestimate_hz = 5\nenabled = false\n")
    cfg = load_config(p)
    assert cfg.fleet.estimate_hz == 5.0 and not cfg.fleet.enabled


# -- the publisher on a real Zenoh session ---------------------------------------------------------------------
def test_publisher_rates_and_content_over_zenoh() -> None:
    from companion.adapters.zenoh_io import ZenohConfig, open_session

    cfg = load_config(None)
    cfg.vehicle = "pubtest"
    svc = CompanionService(cfg)
    C = euler_to_dcm(0.0, 0.0, math.radians(45.0))
    svc.nav = Navigator(cfg.filter, initial=NavState(7.0, math.radians(30.0), math.radians(114.0), 50.0,
                                                     np.array([7.0, 7.0, 0.0]), C))  # fmt: skip
    svc.nav.counters["imu.received"] = 700
    svc.nav.counters["gps_pos.fused"] = 7
    svc.target_system = 4
    ep = f"tcp/127.0.0.1:{free_port(__import__('socket').SOCK_STREAM)}"
    vehicle_side = open_session(ZenohConfig("peer", [ep], []))
    ground = open_session(ZenohConfig("client", [], [ep], connect_timeout_ms=5000))
    got: dict[str, list[bytes]] = {"estimate": [], "health": []}
    subs = [
        ground.declare_subscriber(ESTIMATE_PATTERN, lambda s: got["estimate"].append(s.payload.to_bytes())),
        ground.declare_subscriber(HEALTH_PATTERN, lambda s: got["health"].append(s.payload.to_bytes())),
    ]
    pub = FleetPublisher(vehicle_side, svc.cfg, svc.counters, svc.report.snapshot, lambda: svc.nav.estimate())
    try:
        # Wait until the subscription has reached the publisher's side (bounded, no timing assert).
        deadline = time.monotonic() + 20.0
        while not got["health"] and time.monotonic() < deadline:
            pub._next["health"] = 0.0
            pub.tick(1e9)
            time.sleep(0.05)
        assert got["health"], "no health message arrived"
        got["estimate"].clear()
        got["health"].clear()
        pub._next = {"estimate": 0.0, "health": 0.0}
        # 2 Hz estimate and 1 Hz health on the service's monotonic clock: 0, 0.5, 1.0 s and 0, 1.0 s.
        for now in (100.0, 100.1, 100.4, 100.5, 100.9, 101.0):
            pub.tick(now)
        deadline = time.monotonic() + 10.0
        while (len(got["estimate"]) < 3 or len(got["health"]) < 2) and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.2)  # nothing more is on its way
    finally:
        pub.close()
        for s in subs:
            s.undeclare()
        ground.close()
        vehicle_side.close()
    assert len(got["estimate"]) == 3 and len(got["health"]) == 2
    ests = [decode_estimate(p) for p in got["estimate"]]
    assert [e.seq for e in ests] == [ests[0].seq, ests[0].seq + 1, ests[0].seq + 2]
    e = ests[-1]
    assert e.vehicle == "pubtest" and e.initialized and e.time_usec == 7_000_000
    assert (e.lat_deg, e.lon_deg, e.alt_m) == pytest.approx((30.0, 114.0, 50.0))
    assert math.degrees(e.yaw_rad) == pytest.approx(45.0) and e.sd_yaw_rad > 0
    assert not e.healthy and e.vision_enabled and not e.vision_active  # no IMU has arrived
    h = decode_health(got["health"][-1])
    assert (h.vehicle, h.system_id, h.autopilot_heard, h.imu_received, h.gps_fused) == ("pubtest", 4, True, 700, 7)
    assert not h.link_up and math.isnan(h.latency_median_ms)
    assert svc.counters["fleet.estimate"] >= 3 and svc.counters["fleet.put_error"] == 0


@pytest.mark.parametrize(
    "args",
    [
        ["fleet", "--duration", "-1"],
        ["fleet", "--connect", "not an endpoint"],
        ["fleet", "--stale-after", "10", "--forget-after", "5"],
        ["router", "--listen", "nope"],
        ["router", "--status-interval", "0"],
    ],
)
def test_bad_arguments_one_line_exit_2(args: list[str]) -> None:
    p = subprocess.run([str(BIN / "companion"), *args], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "error" in p.stderr


# -- end to end ------------------------------------------------------------------------------------------------
ORIGIN = (30.0, 114.0)  # the paper scenario's start (companion-sitl --describe)
VEHICLES = {"alpha": 1, "bravo": 2}  # name → MAVLink system id of its simulated autopilot


def _rows(path: Path) -> list[dict]:
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):  # a line being written
            out.append(json.loads(line))
    return out


def _wait_rows(path: Path, pred, what: str, timeout: float, procs: list[subprocess.Popen]) -> list[dict]:
    """The viewer's rows once ``pred(rows)`` holds (bounded wait; fails early if a process died)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = _rows(path)
        if pred(rows):
            return rows
        dead = [p.args[:3] for p in procs if p.poll() not in (None, 0)]
        assert not dead, f"died while waiting for {what}: {dead}"
        time.sleep(0.25)
    raise AssertionError(f"timed out waiting for {what}; last rows: {_rows(path)[-4:]}")


def _latest(rows: list[dict]) -> dict[str, dict]:
    return {r["vehicle"]: r for r in rows}


@pytest.mark.live
def test_two_vehicles_one_router_fleet_viewer(tmp_path: Path) -> None:
    import socket

    router_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    comp, viewer = str(BIN / "companion"), tmp_path / "fleet.log"
    with contextlib.ExitStack() as stack:
        procs: list[subprocess.Popen] = []

        def start(args: list[str], name: str) -> subprocess.Popen:
            p = stack.enter_context(process(args, tmp_path / f"{name}.log"))
            procs.append(p)
            return p

        router = start([comp, "router", "--listen", router_ep, "--status-interval", "2"], "router")
        view_args = [comp, "fleet", "--connect", router_ep, "--json", "--interval", "0.5", "--stale-after", "2"]
        view = start(view_args, "fleet")  # JSON lines; a log line in between is skipped by _rows
        links, services = {}, {}
        for name in VEHICLES:
            port = free_port()
            links[name] = port
            cfg = tmp_path / f"{name}.toml"
            cfg.write_text(f'vehicle = "{name}"\n[fleet]\nestimate_hz = 5.0\nhealth_hz = 2.0\n')
            services[name] = start(
                [comp, "run", "--config", str(cfg), "--link", f"udpin:127.0.0.1:{port}", "--no-record",
                 "--zenoh-listen", f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}", "--zenoh-connect", router_ep,
                 "--health-file", str(tmp_path / f"{name}.health.json")],
                name,
            )  # fmt: skip
        # Both companions reach the viewer through the router before any autopilot exists.
        _wait_rows(
            viewer,
            lambda rows: {r["vehicle"] for r in rows if r["state"] == "no autopilot"} >= set(VEHICLES),
            "both vehicles waiting for their autopilots",
            45.0,
            procs,
        )
        sims = {}
        for i, (name, sysid) in enumerate(VEHICLES.items()):
            sims[name] = start(
                sitl_cmd("--scenario", "paper", "--link", f"udpout:127.0.0.1:{links[name]}", "--speedup", "3",
                         "--duration", "45", "--seed", str(11 + i), "--sysid", str(sysid)),
                f"sitl_{name}",
            )  # fmt: skip

        def flying(rows: list[dict]) -> bool:
            last = _latest(rows)
            return all(
                v in last and last[v]["initialized"] and last[v]["healthy"] and not last[v]["stale"]
                and last[v]["health"] is not None and last[v]["health"]["gps_fused"] >= 3
                for v in VEHICLES
            )  # fmt: skip

        rows = _wait_rows(viewer, flying, "both vehicles flying", 60.0, procs)
        for name, sysid in VEHICLES.items():
            r = _latest(rows)[name]
            assert r["health"]["system_id"] == sysid and r["health"]["link_up"]  # two distinct vehicles
            north = (r["lat_deg"] - ORIGIN[0]) * 111_000.0
            east = (r["lon_deg"] - ORIGIN[1]) * 111_000.0 * math.cos(math.radians(ORIGIN[0]))
            assert math.hypot(north, east) < 1000.0 and 30.0 < r["alt_m"] < 70.0, r  # near the sitl's origin
            assert 5.0 < r["speed_mps"] < 20.0, r  # the paper's 11 m/s
            for k in ("roll_deg", "pitch_deg", "yaw_deg", "sd_yaw_deg"):
                assert math.isfinite(r[k]), r
            assert abs(r["roll_deg"]) < 10.0 and abs(r["pitch_deg"]) < 10.0, r
            assert r["state"].startswith(("active", "standby")), r
        # The scripting form: a second viewer, one table, then exit.
        once = subprocess.run([comp, "fleet", "--connect", router_ep, "--once", "--duration", "2"],
                              capture_output=True, text=True, timeout=60)  # fmt: skip
        assert once.returncode == 0, once.stderr
        table = once.stdout.splitlines()
        assert "2 vehicle(s)" in table[0] and table[1].split()[0] == "VEHICLE", once.stdout
        assert {line.split()[0] for line in table[2:] if line} == set(VEHICLES), once.stdout
        # One companion stops: the viewer keeps its row, marked stale, while the other one goes on.
        services["bravo"].terminate()
        services["bravo"].wait(timeout=20)
        assert services["bravo"].returncode == 0

        def bravo_stale(rows: list[dict]) -> bool:
            last = _latest(rows)
            return "bravo" in last and last["bravo"]["stale"] and not last["alpha"]["stale"]

        rows = _wait_rows(viewer, bravo_stale, "bravo shown stale", 30.0, procs)
        last = _latest(rows)
        assert last["bravo"]["state"] == "STALE" and last["bravo"]["lat_deg"] is not None
        for name in VEHICLES:
            sims[name].wait(timeout=60)
            assert sims[name].returncode == 0, (tmp_path / f"sitl_{name}.log").read_text()[-2000:]
        services["alpha"].terminate()
        services["alpha"].wait(timeout=20)
        view.terminate()
        view.wait(timeout=20)
        router.terminate()
        router.wait(timeout=20)
    assert services["alpha"].returncode == 0 and view.returncode == 0 and router.returncode == 0
    health = json.loads((tmp_path / "alpha.health.json").read_text())
    assert health["service"]["fleet.estimate"] > 10 and not health["service"].get("fleet.put_error")
    for log in tmp_path.glob("*.log"):
        assert "Traceback" not in log.read_text(), log.read_text()[-3000:]


def test_sitl_sysid_option() -> None:
    p = subprocess.run(sitl_cmd("--sysid", "256"), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--sysid" in p.stderr and len(p.stderr.strip().splitlines()) == 1
