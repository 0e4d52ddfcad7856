"""One input path: IMU and GPS from MAVLink, a DataFlash log and a PX4 ULog are gated and counted in one place
(``CompanionService.take``, :func:`companion.adapters.samples.imu_reason`), so a replay decides as the flight."""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest

from companion.adapters.dataflash_ingest import DataflashImu, DataflashImuBlend, dataflash_gps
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
    health and not integrated, as RAW_IMU with that rate would be; every other record reaches the filter. Blended
    (the default for its three IMUs), an instant with any instance out of range is dropped whole: four instants
    of the crash (239.14-239.20 s: IMU3, then all three, IMU2 and IMU3, IMU3), and only those."""
    path = shared_data("mavlink", "arducopter_real_log171.bin")
    res = Replayer(load_config(None), progress=False, imu_instance=0).run(path)
    svc = res.service
    assert svc.counters["imu.absurd"] == 1
    assert svc.health()["service"]["imu.absurd"] == 1
    assert svc.nav.counters["imu.received"] == res.inputs["IMU"] - 1
    assert svc.counters["gps.no_3d_fix"] == 161 and svc.nav.counters["gps.received"] == 1038

    res = Replayer(load_config(None), progress=False).run(path)
    svc = res.service
    assert res.imu_blend == ("IMU", "IMU2", "IMU3")
    assert svc.counters["imu.absurd"] == 4 and svc.counters["imu.incomplete"] == 0
    assert svc.nav.counters["imu.received"] == res.inputs["IMU"] - 4 == res.imu.n
    assert svc.counters["gps.no_3d_fix"] == 161 and svc.nav.counters["gps.received"] == 1038


def _blend_set(blend: DataflashImuBlend, t_us: int, gyro_x: list[float], acc_z: float = -9.8):
    out = None
    for mtype, gx in zip(blend.types, gyro_x, strict=True):
        out = blend.convert(_df(mtype, TimeUS=t_us, GyrX=gx, GyrY=0.0, GyrZ=0.0, AccX=0.0, AccY=0.0, AccZ=acc_z))
    return out


def test_dataflash_blend_weights_the_quiet_instances_and_keeps_the_first_ones_bias() -> None:
    """Three instances of one motion: the first with 20x the others' noise on x gets almost no weight there, the
    blend's noise is near the quiet ones' mean, and a constant offset of the second (its bias) is not in the
    blend; a set is released on its last record, a set missing an instance is dropped as incomplete."""
    rng = np.random.default_rng(4)
    blend = DataflashImuBlend(nominal_rate_hz=50.0)
    n, sd = 3000, np.array([0.2, 0.01, 0.01])
    motion = 0.5 * np.sin(np.arange(n) * 0.05)
    out = []
    for k in range(n):
        gx = motion[k] + np.array([0.0, 0.3, 0.0]) + sd * rng.standard_normal(3)
        t_us = 1_000_000 + 20_000 * k
        assert blend.convert(_df("IMU", TimeUS=t_us, GyrX=gx[0], GyrY=0.0, GyrZ=0.0, AccX=0.0, AccY=0.0,
                                 AccZ=-9.8)) is None  # fmt: skip
        got = _blend_set_rest(blend, t_us, gx)
        assert got.reason == "ok" and got.sample.dt_s == pytest.approx(0.02)
        out.append(got.sample.dtheta_b_rad[0] / 0.02)
    err = np.array(out[1000:]) - motion[1000:]
    # the quiet pair shares the rest, neither below a third (each σ² at least half the pair's variance)
    assert blend.weights[0, 0] < 0.01 and 0.32 < blend.weights[1, 0] < 0.68
    assert abs(err.mean()) < 0.03  # the first instance's bias (zero), not the quiet pair's 0.15 or the mean's 0.1
    assert 0.005 < err.std() < 0.009  # near the quiet pair's σ/√2 (0.007); equal weights would give 0.067
    # IMU, IMU2, then IMU of a later instant: the set without IMU3 is dropped
    assert blend.convert(_df("IMU", TimeUS=90_000_000, GyrX=0.0, GyrY=0.0, GyrZ=0.0, AccX=0.0, AccY=0.0,
                             AccZ=-9.8)) is None  # fmt: skip
    assert blend.convert(_df("IMU2", TimeUS=90_000_000, GyrX=0.0, GyrY=0.0, GyrZ=0.0, AccX=0.0, AccY=0.0,
                             AccZ=-9.8)) is None  # fmt: skip
    assert _blend_set(blend, 90_020_000, [0.0, 0.0, 0.0]) is not None
    got = blend.convert(_df("IMU", TimeUS=90_040_000, GyrX=0.0, GyrY=0.0, GyrZ=0.0, AccX=0.0, AccY=0.0, AccZ=-9.8))
    assert got is None
    got = blend.convert(_df("IMU", TimeUS=90_060_000, GyrX=0.0, GyrY=0.0, GyrZ=0.0, AccX=0.0, AccY=0.0, AccZ=-9.8))
    assert got is not None and got.sample is None and got.reason == "incomplete"
    # an implausible instance drops the whole instant
    got = _blend_set(blend, 90_080_000, [0.0, SATURATED_GYRO_RPS, 0.0])
    assert got.sample is None and got.reason == "absurd"


def _blend_set_rest(blend: DataflashImuBlend, t_us: int, gx) -> object:
    out = None
    for mtype, g in zip(blend.types[1:], gx[1:], strict=True):
        out = blend.convert(_df(mtype, TimeUS=t_us, GyrX=g, GyrY=0.0, GyrZ=0.0, AccX=0.0, AccY=0.0, AccZ=-9.8))
    return out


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
