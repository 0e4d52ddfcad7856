"""`companion replay FILE.ulg`: PX4 ULog through the same core path as the other logs, on ULog files written
here from a simulated flight (pyulog reads ULog, it does not write it: the writer below follows the format's
documentation, https://docs.px4.io/main/en/dev_log/ulog_file_format.html)."""

from __future__ import annotations

import math
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from companion.onboard.config import load_config
from companion.onboard.service import CompanionService
from companion.record.replay import Replayer, ReplayError, _SinkConn
from sitl.scenarios import make_scenario, simulate

from .e2e_util import BIN

pytest.importorskip("pyulog")

GPS_LATENCY_S = 0.2  # the fix is published this long after its epoch (the replay's default gps.epoch_delay_s)

# Topic formats as PX4 logs them (a subset of the fields: the format is self-describing).
FORMATS = {
    "sensor_combined": [
        ("uint64_t", "timestamp"), ("float[3]", "gyro_rad"), ("uint32_t", "gyro_integral_dt"),
        ("int32_t", "accelerometer_timestamp_relative"), ("float[3]", "accelerometer_m_s2"),
        ("uint32_t", "accelerometer_integral_dt"), ("uint8_t", "accelerometer_clipping"),
    ],
    "vehicle_imu": [
        ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("uint32_t", "accel_device_id"),
        ("float[3]", "delta_angle"), ("float[3]", "delta_velocity"), ("uint16_t", "delta_angle_dt"),
        ("uint16_t", "delta_velocity_dt"),
    ],
    # PX4 ≤ 1.13: degE7 and mm
    "vehicle_gps_position": [
        ("uint64_t", "timestamp"), ("int32_t", "lat"), ("int32_t", "lon"), ("int32_t", "alt"),
        ("float", "s_variance_m_s"), ("uint8_t", "fix_type"), ("float", "eph"), ("float", "epv"),
        ("float", "vel_n_m_s"), ("float", "vel_e_m_s"), ("float", "vel_d_m_s"), ("bool", "vel_ned_valid"),
        ("uint8_t", "satellites_used"),
    ],
    # PX4 1.14 on: degrees (double) and metres
    "sensor_gps": [
        ("uint64_t", "timestamp"), ("double", "latitude_deg"), ("double", "longitude_deg"),
        ("double", "altitude_msl_m"), ("float", "s_variance_m_s"), ("uint8_t", "fix_type"), ("float", "eph"),
        ("float", "epv"), ("float", "vel_n_m_s"), ("float", "vel_e_m_s"), ("float", "vel_d_m_s"),
        ("bool", "vel_ned_valid"), ("uint8_t", "satellites_used"),
    ],
}  # fmt: skip
PACK = {"uint64_t": "Q", "uint32_t": "I", "int32_t": "i", "uint16_t": "H", "uint8_t": "B", "bool": "B",
        "float": "f", "double": "d"}  # fmt: skip


def _msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def _struct(fields: list[tuple[str, str]]) -> struct.Struct:
    fmt = "<"
    for t, _ in fields:
        base, n = (t.split("[")[0], int(t.split("[")[1][:-1])) if "[" in t else (t, 1)
        fmt += PACK[base] * n
    return struct.Struct(fmt)


def write_ulog(path: Path, rows: list[tuple[int, str, tuple]], formats: dict | None = None) -> None:
    """A ULog with the topics of ``rows`` ((timestamp µs, topic, field values in ``formats`` order, by default
    FORMATS)), sorted by time."""
    formats = FORMATS if formats is None else formats
    topics = sorted({r[1] for r in rows})
    out = bytearray(b"ULog\x01\x12\x35" + b"\x01" + struct.pack("<Q", 0))
    out += _msg(b"B", bytes(16) + bytes(24))  # flag bits: no compat/incompat flags, no appended data
    for name in topics:
        out += _msg(b"F", f"{name}:{';'.join(f'{t} {f}' for t, f in formats[name])};".encode())
    key = "sys_name"
    out += _msg(b"I", bytes([len("char[4] " + key)]) + f"char[4] {key}".encode() + b"PX4\x00")
    for msg_id, name in enumerate(topics):
        out += _msg(b"A", struct.pack("<BH", 0, msg_id) + name.encode())
    packers = {name: (i, _struct(formats[name])) for i, name in enumerate(topics)}
    for _, name, values in sorted(rows, key=lambda r: r[0]):
        msg_id, st = packers[name]
        out += _msg(b"D", struct.pack("<H", msg_id) + st.pack(*values))
    path.write_bytes(bytes(out))


# The paper scenario flies the paper's IMU; the filter assumes it (the service's previous default densities).
SIM_PROFILE = "paper-raw-imu"


@pytest.fixture(scope="module")
def sim():
    return simulate(make_scenario("paper", duration_s=60.0), 11, camera=False)


def _rows(sim, imu_topic: str, gps_topic: str) -> list[tuple[int, str, tuple]]:
    rows = []
    for s in sim.imu:
        t_us, dt_us = round(s.time_s * 1e6), round(s.dt_s * 1e6)
        dth, dv = (np.asarray(x, float) for x in (s.dtheta_b_rad, s.dvel_b_mps))
        if imu_topic == "sensor_combined":
            rows.append((t_us, imu_topic, (t_us, *(dth / s.dt_s), dt_us, 0, *(dv / s.dt_s), dt_us, 0)))
        else:
            rows.append((t_us, imu_topic, (t_us + 500, t_us, 1, *dth, *dv, dt_us, dt_us)))
    for _, f in sim.gps:
        pub = round((f.time_s + GPS_LATENCY_S) * 1e6)
        lat, lon = math.degrees(f.lat_rad), math.degrees(f.lon_rad)
        if gps_topic == "vehicle_gps_position":
            pos = (round(lat * 1e7), round(lon * 1e7), round(f.alt_m * 1e3))
        else:
            pos = (lat, lon, f.alt_m)
        v = np.nan_to_num(np.asarray(f.vel_n_mps, float))
        acc = (f.vel_acc_mps or 0.0, 3, f.h_acc_m or 0.0, f.v_acc_m or 0.0)
        rows.append((pub, gps_topic, (pub, *pos, *acc, *v, 1, 12)))
    return rows


def _direct(sim) -> list:
    """The same flight's samples handed to the service in the core's types, in arrival order: the reference."""
    cfg = load_config(None, SIM_PROFILE)
    cfg.zenoh.enabled = False
    svc = CompanionService(cfg, _SinkConn(pack=False), None, replay=True)
    out: list = []
    svc.on_estimate = lambda t, e: out.append((t, e))
    for _, kind, x in sim.events():
        if kind == sim.IMU:
            svc.process_imu(x)
        elif kind == sim.GPS:
            svc.process_gps(x)
    return out


def _euler(estimates, after_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    est = [(t, e) for t, e in estimates if t >= after_s]
    return (np.array([t for t, _ in est]), np.array([e.euler_rad for _, e in est]),
            np.array([e.sd_euler_rad for _, e in est]))  # fmt: skip


def _wrap_deg(x: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs((x + np.pi) % (2 * np.pi) - np.pi))


@pytest.mark.parametrize(
    ("imu_topic", "gps_topic"), [("sensor_combined", "vehicle_gps_position"), ("vehicle_imu", "sensor_gps")]
)
def test_ulog_replay_tracks_the_truth(sim, tmp_path: Path, imu_topic: str, gps_topic: str) -> None:
    """Both IMU topics and both GPS unit conventions: every sample reaches the filter; after 30 s roll and pitch
    are within 1° of the truth and yaw within 3σ of it (this flight without vision leaves the heading to the
    turns: σ ≈ 10°), the position within 10 m; and the estimates are those of the same samples handed to the
    core directly, to 0.5° in roll/pitch and 0.2σ in yaw (the ULog's float32 rates, the fixes' 0.2 s publication
    delay and PX4's already coning-corrected increments are all that differs; measured: 0.23°, 0.9° of 10°)."""
    path = tmp_path / "f.ulg"
    write_ulog(path, _rows(sim, imu_topic, gps_topic))
    res = Replayer(load_config(None, SIM_PROFILE), progress=False).run(path)
    assert res.kind == "ulog" and res.truncated is None
    assert res.imu.n == len(sim.imu) and res.gps.n == len(sim.gps)
    assert res.inputs[imu_topic] == len(sim.imu) and res.inputs[gps_topic] == len(sim.gps)
    nav = res.service.nav
    assert nav.counters["gps.received"] == len(sim.gps) and nav.initialized
    t, eul, sd = _euler(res.estimates, 30.0)
    assert len(t) > 100
    err = _wrap_deg(eul - sim.truth.state(t).euler_rad)
    assert err[:, :2].max() < 1.0 and (err[:, 2] < 3 * np.degrees(sd[:, 2])).all(), err.max(axis=0)
    t_ref, eul_ref, _ = _euler(_direct(sim), 30.0)
    # The output epochs of the two runs need not coincide: the reference interpolated (yaw unwrapped) to ours
    ref = np.column_stack([np.interp(t, t_ref, np.unwrap(eul_ref[:, k])) for k in range(3)])
    diff = _wrap_deg(eul - ref)
    assert diff[:, :2].max() < 0.5 and (diff[:, 2] < 0.2 * np.degrees(sd[:, 2])).all(), diff.max(axis=0)
    # Position: a unit slip (degE7 as degrees, mm as m) would be kilometres off
    t_end, e_end = res.estimates[-1]
    s_end = sim.truth.state([t_end])
    north_m = (e_end.lat_rad - s_end.lat_rad[0]) * 6.371e6
    east_m = (e_end.lon_rad - s_end.lon_rad[0]) * 6.371e6 * math.cos(e_end.lat_rad)
    assert math.hypot(north_m, east_m) < 10.0 and abs(e_end.alt_m - s_end.alt_m[0]) < 10.0


def test_ulog_without_imu_topic_is_refused(sim, tmp_path: Path) -> None:
    path = tmp_path / "gps_only.ulg"
    write_ulog(path, [r for r in _rows(sim, "sensor_combined", "sensor_gps") if r[1] == "sensor_gps"])
    with pytest.raises(
        ReplayError, match=rf"no sensor_combined or vehicle_imu data; topics read: sensor_gps {len(sim.gps)}$"
    ):
        Replayer(load_config(None), progress=False).run(path)


def test_ulog_topic_without_its_fields_is_refused(sim, tmp_path: Path) -> None:
    """A sensor_combined of an unknown layout (no gyro_rad): one clear line, nothing half-replayed."""
    path = tmp_path / "odd.ulg"
    odd = {**FORMATS, "sensor_combined": [("uint64_t", "timestamp"), ("float[3]", "gyro")]}
    write_ulog(path, [(t, "sensor_combined", (t, 0.0, 0.0, 0.0)) for t in range(10_000, 1_000_000, 10_000)], odd)
    with pytest.raises(ReplayError, match=r"a ULog topic lacks the fields needed \(KeyError: 'gyro_rad\[0\]'\)"):
        Replayer(load_config(None), progress=False).run(path)


def test_bad_ulogs_one_line(tmp_path: Path) -> None:
    """Not a ULog, a damaged header: one clear line, exit status 2."""
    for name, content, says in [
        ("garbage.ulg", b"\x00\x01garbage and more garbage", "not a PX4 ULog"),
        (
            "header.ulg",
            b"ULog\x01\x12\x35\x01",
            "cannot read as a PX4 ULog (ULogException: Invalid file format (Header too short))",
        ),
    ]:
        p = tmp_path / name
        p.write_bytes(content)
        r = subprocess.run([str(BIN / "companion"), "replay", str(p), "--quiet"], capture_output=True, text=True)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "Traceback" not in r.stderr and says in r.stderr, r.stderr


def test_cut_ulog_replays_to_the_cut_and_says_where(sim, tmp_path: Path) -> None:
    """A ULog cut inside a data message (a power cut): what is before it replays; the cut is named; exit 3."""
    full = tmp_path / "f.ulg"
    write_ulog(full, _rows(sim, "sensor_combined", "vehicle_gps_position"))
    data = full.read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[:-7])
    res = Replayer(load_config(None), progress=False).run(cut)
    assert res.truncated is not None and res.truncated.startswith("truncated at byte "), res.truncated
    assert "its last message is cut off" in res.truncated
    assert res.imu.n + res.gps.n == len(sim.imu) + len(sim.gps) - 1  # all but the message cut
    r = subprocess.run([str(BIN / "companion"), "replay", str(cut), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 3 and r.stderr.strip().splitlines()[-1].endswith("were replayed"), r.stderr
