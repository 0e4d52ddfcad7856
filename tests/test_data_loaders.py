"""Loaders of the real recordings, on the real files: row counts, rates, units, spot values checked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.analysis.data import euroc, rtk_drive

from .conftest import shared_data


def test_rtk_imu() -> None:
    imu = rtk_drive.load_imu(shared_data("rtk_drive", "imu_1934.csv"))
    assert len(imu.t_gpst_s) == 54_860  # every line is data (no header line in this copy)
    assert 1 / np.median(np.diff(imu.t_gpst_s)) == pytest.approx(100.0, rel=1e-3)
    assert imu.t_gpst_s[-1] - imu.t_gpst_s[0] == pytest.approx(548.6, abs=0.01)  # the tag file's span
    # First row by hand: 0.119,0.027,1.013 g and -0.671,3.082,0.198 deg/s.
    np.testing.assert_allclose(imu.accel_mps2[0], np.array([0.119, 0.027, 1.013]) * 9.80665)
    np.testing.assert_allclose(imu.gyro_rps[0], np.radians([-0.671, 3.082, 0.198]))
    # Standing still at the start: the specific force is about 1 g.
    assert np.linalg.norm(np.mean(imu.accel_mps2[:200], axis=0)) == pytest.approx(9.9, abs=0.2)
    assert abs(imu.t_gpst_s[0] - 1752003261.854) < 1e-3  # 2025-07-08 19:34:21.854 GPST, from the tag header


def test_rtk_pos() -> None:
    pos = rtk_drive.load_pos(shared_data("rtk_drive", "gnss_1934_sf.pos"))
    assert len(pos.t_gpst_s) == 2_197 and int((pos.q == 1).sum()) == 2_189
    assert 1 / np.median(np.diff(pos.t_gpst_s)) == pytest.approx(4.0)
    assert math.degrees(pos.lat_rad[0]) == pytest.approx(40.0966268)
    assert math.degrees(pos.lon_rad[0]) == pytest.approx(-105.1474483)
    assert pos.h_m[0] == pytest.approx(1601.474)
    np.testing.assert_allclose(pos.vel_ned_mps[0], [0.010, -0.002, -0.009])  # vu = +0.009 → down = −0.009
    assert pos.t_gpst_s[0] == pytest.approx(1752003258.499)  # 2025/07/08 19:34:18.499


def test_euroc_imu_and_truth() -> None:
    imu = euroc.load_imu(shared_data("euroc_v1_01", "imu0.csv"))
    tr = euroc.load_truth(shared_data("euroc_v1_01", "truth_20hz.csv"))
    assert len(imu.t_s) == 29_120 and 1 / np.median(np.diff(imu.t_s)) == pytest.approx(200.0, rel=1e-3)
    np.testing.assert_allclose(imu.gyro_rps[0], [-0.0020943951023931952, 0.017453292519943295, 0.07749261878854824])
    assert np.linalg.norm(imu.accel_mps2[0]) == pytest.approx(9.81, abs=0.1)
    assert 1 / np.median(np.diff(tr.t_s)) == pytest.approx(20.0, rel=1e-3)
    np.testing.assert_allclose(np.linalg.norm(tr.q_s_w, axis=1), 1.0, atol=1e-4)
    assert tr.bias_gyro_rps[0, 2] == pytest.approx(0.0770299)  # the README's 0.077 rad/s gyro z bias
    np.testing.assert_allclose(euroc.world_to_ned(np.array([1.0, 2.0, 3.0])), [2.0, 1.0, -3.0])
