"""Unit conversions of the MAVLink ingest adapter, against hand-computed values and a real ArduPilot SITL log."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.adapters.mavlink_ingest import ImuIngest, gps_fix
from companion.adapters.mavlink_io import mavlink, mavutil

from .conftest import shared_data


def _raw(t_us: int, acc=(0, 0, -1000), gyr=(0, 0, 0)):
    return mavlink.MAVLink_raw_imu_message(t_us, *acc, *gyr, 0, 0, 0, 0, 0)


def test_raw_imu_units() -> None:
    ing = ImuIngest("RAW_IMU", nominal_rate_hz=100.0)
    r = ing.convert(_raw(1_000_000, (1000, -500, -1000), (500, -250, 1)))
    s = r.sample
    assert r.reason == "ok" and s.time_s == 1.0 and s.dt_s == pytest.approx(0.01)
    np.testing.assert_allclose(s.dvel_b_mps / s.dt_s, [9.80665, -4.903325, -9.80665])
    np.testing.assert_allclose(s.dtheta_b_rad / s.dt_s, [0.5, -0.25, 0.001])
    s2 = ing.convert(_raw(1_002_500)).sample  # 400 Hz spacing: dt from the timestamps
    assert s2.dt_s == pytest.approx(0.0025)


def test_scaled_and_highres_units() -> None:
    ing = ImuIngest("SCALED_IMU2")
    m = mavlink.MAVLink_scaled_imu2_message(2500, 0, 1000, 0, 100, 0, 0, 0, 0, 0, 0)
    s = ing.convert(m).sample
    assert s.time_s == 2.5
    np.testing.assert_allclose(s.dvel_b_mps / s.dt_s, [0, 9.80665, 0])
    np.testing.assert_allclose(s.dtheta_b_rad / s.dt_s, [0.1, 0, 0])
    ing = ImuIngest("HIGHRES_IMU")
    m = mavlink.MAVLink_highres_imu_message(3_000_000, 0.1, 0.2, -9.7, 0.01, 0.02, 0.03, 0, 0, 0, 0, 0, 0, 20, 63, 0)
    s = ing.convert(m).sample
    np.testing.assert_allclose(s.dvel_b_mps / s.dt_s, [0.1, 0.2, -9.7], rtol=1e-6)
    np.testing.assert_allclose(s.dtheta_b_rad / s.dt_s, [0.01, 0.02, 0.03], rtol=1e-6)


def test_absurd_and_nonfinite_imu_dropped() -> None:
    ing = ImuIngest("RAW_IMU")
    assert ing.convert(_raw(1, (32000, 0, 0))).reason == "absurd"
    assert ing.convert(_raw(1, (0, 0, 0), (0, 32000, 0))).reason == "absurd"
    ing = ImuIngest("HIGHRES_IMU")
    m = mavlink.MAVLink_highres_imu_message(1, float("nan"), 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 63, 0)
    assert ing.convert(m).reason == "malformed"
    with pytest.raises(ValueError):
        ImuIngest("NOT_AN_IMU")


def _gps(**kw):
    base = dict(
        time_usec=5_000_000,
        fix_type=3,
        lat=300000000,
        lon=1140000000,
        alt=50000,
        eph=100,
        epv=100,
        vel=1100,
        cog=9000,
        satellites_visible=12,
        alt_ellipsoid=0,
        h_acc=3700,
        v_acc=1000,
        vel_acc=100,
        hdg_acc=0,
        yaw=0,
    )
    base.update(kw)
    return mavlink.MAVLink_gps_raw_int_message(**base)


def test_gps_raw_int_units() -> None:
    r = gps_fix(_gps(), imu_time_s=None)
    f = r.sample
    assert r.reason == "ok" and f.time_s == 5.0
    assert f.lat_rad == pytest.approx(math.radians(30.0)) and f.lon_rad == pytest.approx(math.radians(114.0))
    assert f.alt_m == 50.0
    np.testing.assert_allclose(f.vel_n_mps[:2], [0.0, 11.0], atol=1e-12)
    assert np.isnan(f.vel_n_mps[2]) and not f.has_vel_d  # GPS_RAW_INT has no vertical velocity
    assert (f.h_acc_m, f.v_acc_m, f.vel_acc_mps) == (3.7, 1.0, 0.1)
    f0 = gps_fix(_gps(h_acc=0, v_acc=0, vel_acc=0), None).sample
    assert f0.h_acc_m is None and f0.v_acc_m is None and f0.vel_acc_mps is None
    assert np.isnan(gps_fix(_gps(vel=65535), None).sample.vel_n_mps[0])


def test_gps_no_fix_and_epoch_time() -> None:
    assert gps_fix(_gps(fix_type=2), None).reason == "no_3d_fix"
    assert gps_fix(_gps(fix_type=0), None).reason == "no_3d_fix"
    epoch = _gps(time_usec=1_700_000_000_000_000)  # ArduPilot stamps GPS_RAW_INT in UNIX time
    assert gps_fix(epoch, None).reason == "no_time_reference"
    f = gps_fix(epoch, imu_time_s=100.0, epoch_delay_s=0.2).sample
    assert f.time_s == pytest.approx(99.8)
    assert gps_fix(epoch, imu_time_s=100.0, epoch_delay_s=0.2, delay_s=0.07).sample.time_s == pytest.approx(99.8)


def test_gps_boot_stamp_is_the_reception() -> None:
    """A boot-time stamp (ArduPilot: when its driver received the fix) is the fix's time plus the receiver's
    latency ``delay_s``; the UNIX-time rule is not applied to it."""
    boot = _gps(time_usec=31_663_000)
    assert gps_fix(boot, None).sample.time_s == pytest.approx(31.663)
    assert gps_fix(boot, 40.0, epoch_delay_s=0.2, delay_s=0.07).sample.time_s == pytest.approx(31.593)


def test_sitl_tlog_agrees_with_simstate() -> None:
    """ArduPilot SITL log: RAW_IMU and GPS_RAW_INT through the adapter agree with SIMSTATE truth.

    The log streams each message at about 4 Hz, so pairs are matched by log time (within 50 ms). RAW_IMU is
    quantized to 1 mG / 1 mrad/s and filtered, SIMSTATE is the simulator's instantaneous truth; vibration
    and manoeuvres make single pairs differ, so the medians are compared.
    """
    path = shared_data("mavlink", "sitl_vtol.tlog")
    conn = mavutil.mavlink_connection(str(path))
    ing = ImuIngest("RAW_IMU", nominal_rate_hz=4.0)
    imu, sim, gps = [], [], []
    while (m := conn.recv_match()) is not None:
        t = m.get_type()
        if t == "RAW_IMU":
            s = ing.convert(m).sample
            imu.append((m._timestamp, s.dvel_b_mps / s.dt_s, s.dtheta_b_rad / s.dt_s))
        elif t == "SIMSTATE":
            sim.append(
                (
                    m._timestamp,
                    np.array([m.xacc, m.yacc, m.zacc]),
                    np.array([m.xgyro, m.ygyro, m.zgyro]),
                    m.lat * 1e-7,
                    m.lng * 1e-7,
                )
            )
        elif t == "GPS_RAW_INT":
            r = gps_fix(m, None)
            if r.reason == "ok":
                gps.append((m._timestamp, r.sample))
    assert len(imu) > 700 and len(sim) > 800 and len(gps) > 700
    ts = np.array([x[0] for x in sim])
    da, dw, dp = [], [], []
    for t, a, w in imu:
        k = int(np.argmin(np.abs(ts - t)))
        if abs(ts[k] - t) < 0.05:
            da.append(np.linalg.norm(a - sim[k][1]))
            dw.append(np.linalg.norm(w - sim[k][2]))
    for t, f in gps:
        k = int(np.argmin(np.abs(ts - t)))
        if abs(ts[k] - t) < 0.05:
            dn = (math.degrees(f.lat_rad) - sim[k][3]) * 111_320.0
            de = (math.degrees(f.lon_rad) - sim[k][4]) * 111_320.0 * math.cos(f.lat_rad)
            dp.append(math.hypot(dn, de))
    assert len(da) > 300 and len(dp) > 300
    assert np.median(da) < 0.3  # m/s²: 1 mG quantization, filtering, vibration
    assert np.median(dw) < 0.02  # rad/s
    assert np.median(dp) < 3.0  # m: SITL GPS noise and delay at ~14 m/s
    # Units and axes: mean specific force over the flight equals the simulator's, about (0, 0, −g) in FRD.
    mean_a = np.mean([x[1] for x in imu], axis=0)
    np.testing.assert_allclose(mean_a, np.mean([x[1] for x in sim], axis=0), atol=0.1)
    assert -11.0 < mean_a[2] < -9.5
