"""One input path: IMU and GPS from MAVLink, a DataFlash log and a PX4 ULog are gated and counted in one place
(``CompanionService.take``, :func:`companion.adapters.samples.imu_reason`), so a replay decides as the flight."""

from __future__ import annotations

import types
from pathlib import Path

import pytest

from companion.adapters.dataflash_ingest import DataflashImu, dataflash_gps
from companion.adapters.mavlink_ingest import ImuIngest
from companion.adapters.mavlink_io import mavlink
from companion.onboard.config import load_config
from companion.record.replay import Replayer

from .conftest import shared_data

SATURATED_GYRO_RPS = 35.3  # the real log's crash at t = 239.16 s: a 2000 °/s gyro at its limit


def _df(mtype: str, **fields) -> types.SimpleNamespace:
    return types.SimpleNamespace(get_type=lambda: mtype, **fields)


def _df_imu(t_us: int, gyr_y: float) -> types.SimpleNamespace:
    return _df("IMU", TimeUS=t_us, GyrX=0.0, GyrY=gyr_y, GyrZ=0.0, AccX=0.0, AccY=0.0, AccZ=-9.8)


def test_saturated_gyro_is_dropped_alike_from_mavlink_and_dataflash() -> None:
    """The same out-of-range rate is "absurd" in both adapters, and a dropped sample does not set the next dt."""
    enc = mavlink.MAVLink(None)
    raw = enc.raw_imu_encode(1_000_000, 0, 0, -1000, 0, round(SATURATED_GYRO_RPS * 1e3), 0, 0, 0, 0)
    assert ImuIngest("RAW_IMU").convert(raw).reason == "absurd"
    df = DataflashImu(0, nominal_rate_hz=50.0)
    assert df.convert(_df_imu(1_000_000, 0.1)).reason == "ok"
    got = df.convert(_df_imu(1_020_000, SATURATED_GYRO_RPS))
    assert got.sample is None and got.reason == "absurd"
    nxt = df.convert(_df_imu(1_040_000, 0.1)).sample
    assert nxt is not None and nxt.dt_s == pytest.approx(0.04)


def test_dataflash_gps_without_3d_fix_is_a_reason() -> None:
    gps = dict(TimeUS=5_000_000, Lat=-35.0, Lng=149.0, Alt=580.0, Spd=0.0, GCrs=0.0, VZ=0.0, NSats=4)
    assert dataflash_gps(_df("GPS", Status=2, **gps)).reason == "no_3d_fix"
    assert dataflash_gps(_df("GPS", Status=3, **gps)).sample.time_s == pytest.approx(4.8)


def test_real_dataflash_crash_sample_is_counted_not_fused() -> None:
    """Replaying the real ArduCopter log: its one saturated gyro record (the crash) is counted as imu.absurd in
    health and not integrated, as RAW_IMU with that rate would be; every other record reaches the filter."""
    res = Replayer(load_config(None), progress=False).run(shared_data("mavlink", "arducopter_real_log171.bin"))
    svc = res.service
    assert svc.counters["imu.absurd"] == 1
    assert svc.health()["service"]["imu.absurd"] == 1
    assert svc.nav.counters["imu.received"] == res.inputs["IMU"] - 1
    assert svc.counters["gps.no_3d_fix"] == 161 and svc.nav.counters["gps.received"] == 1038


def test_ulog_absurd_and_no_fix_rows_are_counted(tmp_path: Path) -> None:
    pytest.importorskip("pyulog")
    from sitl.scenarios import make_scenario, simulate

    from .test_ulog import _rows, write_ulog

    sim = simulate(make_scenario("paper", duration_s=20.0), 11, camera=False)
    rows = _rows(sim, "sensor_combined", "vehicle_gps_position")
    imu_i = next(i for i, r in enumerate(rows) if r[1] == "sensor_combined" and r[0] > 10_000_000)
    t_us, topic, v = rows[imu_i]
    rows[imu_i] = (t_us, topic, (v[0], v[1], SATURATED_GYRO_RPS + 5.0, *v[3:]))
    gps_i = next(i for i, r in enumerate(rows) if r[1] == "vehicle_gps_position" and r[0] > 12_000_000)
    t_us, topic, v = rows[gps_i]
    rows[gps_i] = (t_us, topic, (*v[:5], 2, *v[6:]))
    path = tmp_path / "f.ulg"
    write_ulog(path, rows)
    res = Replayer(load_config(None), progress=False).run(path)
    svc = res.service
    assert svc.counters["imu.absurd"] == 1 and svc.nav.counters["imu.received"] == len(sim.imu) - 1
    assert svc.counters["gps.no_3d_fix"] == 1 and svc.nav.counters["gps.received"] == len(sim.gps) - 1
