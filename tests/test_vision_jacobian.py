"""The vision H (eqs. 16–23 plus the terms the paper leaves out) agrees with finite differences taken through
the filter's own error definition, including the dependence of the measured direction on R_c."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.nav import earth
from companion.nav import state as st
from companion.nav.config import VisionConfig
from companion.nav.rotation import euler_to_dcm
from companion.nav.types import NavState, TrackFrame
from companion.nav.vision import vision_measurement


def _project(nav: NavState, X_e: np.ndarray, cfg: VisionConfig) -> np.ndarray:
    """Independent pinhole projection of ECEF points (eq. 7 then eq. 16)."""
    Cne = earth.C_n_e(nav.lat_rad, nav.lon_rad)
    p = earth.geodetic_to_ecef(nav.lat_rad, nav.lon_rad, nav.alt_m) + Cne @ nav.C_b_n @ np.asarray(cfg.lever_arm_b_m)
    x_c = (X_e - p) @ (cfg.C_b_c @ nav.C_b_n.T @ Cne.T).T
    return x_c[:, :2] / x_c[:, 2:]


def _pair(rng: np.random.Generator, yaw: float, pitch: float, speed: float):
    lat, lon, alt = math.radians(30.0), math.radians(114.0), 50.0
    C1 = euler_to_dcm(rng.normal(0, 0.1), pitch, yaw)
    v_b = np.array([speed, rng.normal(0, 1), rng.normal(0, 0.5)])
    key = NavState(0.0, lat, lon, alt, C1 @ v_b, C1)
    dt = 0.5
    lat2, lon2, alt2 = earth.displace(lat, lon, alt, key.vel_n_mps * dt)
    C2 = euler_to_dcm(rng.normal(0, 0.1), pitch + rng.normal(0, 0.05), yaw + rng.normal(0, 0.05))
    cur = NavState(dt, lat2, lon2, alt2, key.vel_n_mps.copy(), C2)
    # Landmarks ahead of the keyframe camera, 20–80 m deep.
    cfg = VisionConfig()
    n = 60
    x_c = np.column_stack([rng.uniform(-15, 15, n), rng.uniform(-8, 8, n), rng.uniform(20, 80, n)])
    Cne = earth.C_n_e(lat, lon)
    p1 = earth.geodetic_to_ecef(lat, lon, alt) + Cne @ C1 @ np.asarray(cfg.lever_arm_b_m)
    X_e = p1 + x_c @ (cfg.C_b_c @ C1.T @ Cne.T)
    ids = np.arange(n)
    f1 = TrackFrame(0.0, ids, _project(key, X_e, cfg), 1e-3, seq=1)
    f2 = TrackFrame(dt, ids, _project(cur, X_e, cfg), 1e-3, seq=2)
    return key, cur, f1, f2, cfg


def _y(key, cur, f1, f2, cfg, dt_back, dx):
    """Innovation at estimates perturbed by dx (21: current 15 + clone position/attitude)."""
    est_cur = st.perturb(cur, dx[:15])
    clone_dx = np.zeros(15)
    clone_dx[st.POS] = dx[st.CPOS]
    clone_dx[st.ATT] = dx[st.CATT]
    est_key = st.perturb(key, clone_dx)
    # The current state the filter holds is dt_back later; its nominal at the frame time is back-extrapolated,
    # so a velocity error shows up as −dt_back·δv in the frame-time position.
    est_cur_at_frame = st.perturb(est_cur, np.concatenate([-dt_back * dx[st.VEL], np.zeros(12)]))
    meas, reason, _, _ = vision_measurement(est_key, est_cur_at_frame, f1, f2, dt_back, cfg, np.random.default_rng(0))
    assert meas is not None, reason
    return meas


@pytest.mark.parametrize("joint", [True, False], ids=["5dof", "paper_eq3"])
@pytest.mark.parametrize(
    ("yaw", "pitch", "speed", "dt_back"),
    [(0.5, 0.0, 11.0, 0.0), (math.pi - 1e-7, 0.1, 11.0, 0.05), (-2.0, -0.3, 25.0, 0.0), (1.0, 0.2, 3.0, 0.1)],
)
def test_vision_H_matches_finite_differences(
    yaw: float, pitch: float, speed: float, dt_back: float, joint: bool
) -> None:
    rng = np.random.default_rng(42)
    key, cur, f1, f2, cfg = _pair(rng, yaw, pitch, speed)
    cfg.estimate_rotation = joint
    base = _y(key, cur, f1, f2, cfg, dt_back, np.zeros(21))
    np.testing.assert_allclose(base.y, 0.0, atol=1e-9)  # noiseless tracks and true states: zero innovation
    H = base.H
    for k in range(21):
        eps = 1e-3 if k in (0, 1, 2, 15, 16, 17) else 1e-5  # metres vs radians (GN round-off below 1e-5)
        if 3 <= k < 6:
            eps = 1e-4
        if 9 <= k < 15:
            continue  # biases do not enter the vision measurement
        d = np.zeros(21)
        d[k] = eps
        fd = (_y(key, cur, f1, f2, cfg, dt_back, d).y - _y(key, cur, f1, f2, cfg, dt_back, -d).y) / (2 * eps)
        np.testing.assert_allclose(fd, H[:, k], rtol=2e-4, atol=1e-8 + 1e-4 * np.abs(H).max(), err_msg=f"column {k}")


def test_paper_H_alone_is_not_enough() -> None:
    """With R_c from the gyros (eq. 3) a current-frame yaw error moves the measured direction through R_c alone:
    dropping that term (eq. 23 as printed) is visibly wrong, so the test above can fail."""
    rng = np.random.default_rng(1)
    key, cur, f1, f2, cfg = _pair(rng, 0.3, 0.0, 11.0)
    cfg.estimate_rotation = False
    H = _y(key, cur, f1, f2, cfg, 0.0, np.zeros(21)).H
    eps = 1e-6
    d = np.zeros(21)
    d[st.ATT.start + 2] = eps  # current-frame yaw error enters only through R_c
    fd = (_y(key, cur, f1, f2, cfg, 0.0, d).y - _y(key, cur, f1, f2, cfg, 0.0, -d).y) / (2 * eps)
    assert np.linalg.norm(fd) > 0.1
    np.testing.assert_allclose(fd, H[:, st.ATT.start + 2], rtol=1e-4, atol=1e-8)
