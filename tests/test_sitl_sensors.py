"""IMU, GPS and camera error models, landmarks and scenarios."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.nav import earth
from sitl.scenarios import SimRun, make_scenario, simulate
from sitl.sensors import (
    CameraModel,
    CameraSim,
    GpsModel,
    GpsSim,
    ImuErrorModel,
    ImuSim,
    camera_points,
    epochs_us,
    make_landmarks,
    project,
)
from sitl.trajectory import Truth, make_trajectory


@pytest.fixture(scope="module")
def paper() -> Truth:
    return Truth(make_trajectory("paper"))


@pytest.fixture(scope="module")
def turn() -> Truth:
    return Truth(make_trajectory("turn"))


@pytest.fixture(scope="module")
def paper_landmarks(paper: Truth) -> np.ndarray:
    return make_landmarks(paper, np.random.default_rng(3))


def _gen(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


# ---------------------------------------------------------------- timing


def test_epochs_are_exact_and_coincide(paper: Truth) -> None:
    assert list(epochs_us(3.0, 0.0, 1.0)) == [0, 333333, 666667, 1000000]
    imu = ImuSim(ImuErrorModel(), _gen(0)).samples(paper, 0.0, 3.0)
    assert len(imu) == 300 and imu[0].time_s == 0.01 and imu[-1].time_s == 3.0
    assert all(s.dt_s == 0.01 for s in imu)
    assert [s.time_s for s in imu] == [k / 100 for k in range(1, 301)]
    imu_times = {s.time_s for s in imu}
    gps = GpsSim(GpsModel(rate_hz=5.0), _gen(1)).fixes(paper, 0.0, 3.0)
    cam = CameraSim(CameraModel(), np.zeros((0, 3)), _gen(2)).frames(paper, 0.0, 3.0)
    assert gps[0][1].time_s == 0.0 and cam[0].time_s == 0.0 and len(gps) == 16 and len(cam) == 31
    assert {f.time_s for _, f in gps[1:]} <= imu_times and {f.time_s for f in cam[1:]} <= imu_times
    assert [f.seq for f in cam] == list(range(31))


# ---------------------------------------------------------------- IMU


def test_imu_bias_and_noise_statistics() -> None:
    n, dt = 40000, 0.01
    model = ImuErrorModel(gyro_bias_rps=(1e-3, -2e-3, 3e-3), accel_bias_mps2=(0.01, 0.02, -0.03))
    sim = ImuSim(model, _gen(5))
    dth, dv = sim.corrupt(np.zeros((n, 3)), np.zeros((n, 3)), dt)
    for out, bias, sigma in [(dth, model.gyro_bias_rps, 0.01), (dv, model.accel_bias_mps2, 9.80665e-4)]:
        rate = out / dt
        assert np.all(np.abs(rate.mean(0) - bias) < 5 * sigma / math.sqrt(n))
        assert np.all(np.abs(rate.std(0) / sigma - 1) < 5 / math.sqrt(2 * n))
    # Drawn biases: N(0, σ²) per axis.
    bg = np.array([ImuSim(ImuErrorModel(), _gen(s)).gyro_bias_rps for s in range(1000)]).ravel()
    ba = np.array([ImuSim(ImuErrorModel(), _gen(s)).accel_bias_mps2 for s in range(1000)]).ravel()
    assert abs(bg.mean()) < 5e-3 / math.sqrt(3000) and abs(bg.std() / 1e-3 - 1) < 5 / math.sqrt(6000)
    assert abs(ba.std() / 9.80665e-3 - 1) < 5 / math.sqrt(6000)


def test_imu_bias_random_walk() -> None:
    n, dt, rw = 20000, 0.005, 1e-4
    model = ImuErrorModel(
        gyro_bias_rps=(0.0,) * 3,
        gyro_noise_rps=0.0,
        accel_noise_mps2=0.0,
        gyro_bias_rw_rps_per_sqrt_s=rw,
        accel_bias_rw_mps2_per_sqrt_s=10 * rw,
    )
    sim = ImuSim(model, _gen(6))
    ba0 = sim.accel_bias_mps2.copy()
    dth, dv = sim.corrupt(np.zeros((n, 3)), np.zeros((n, 3)), dt)
    steps = np.diff(dth / dt, axis=0)
    assert np.all(np.abs(steps.std(0) / (rw * math.sqrt(dt)) - 1) < 5 / math.sqrt(2 * n))
    assert np.allclose(sim.gyro_bias_rps, dth[-1] / dt) and np.allclose(sim.accel_bias_mps2, dv[-1] / dt)
    assert np.all(np.abs(np.diff(dv / dt, axis=0)).max(0) < 10 * rw * math.sqrt(dt) * 6)
    assert not np.allclose(sim.accel_bias_mps2, ba0)


def test_imu_samples_are_truth_increments_plus_bias(turn: Truth) -> None:
    model = ImuErrorModel(
        rate_hz=400.0, gyro_bias_rps=(1e-3,) * 3, accel_bias_mps2=(0.01,) * 3, gyro_noise_rps=0.0, accel_noise_mps2=0.0
    )
    samples = ImuSim(model, _gen(0)).samples(turn, 9.0, 21.5)  # spans two 10 s chunks
    assert len(samples) == 5000 and samples[0].time_s == 9.0025 and samples[-1].time_s == 21.5
    t1 = np.array([s.time_s for s in samples])
    dth, dv = turn.imu_increments(t1 - 0.0025, t1)
    # atol: t1 − 0.0025 differs from the sampler's t_{k−1} = (k−1)·2500 µs by round-off (~1e-15 s).
    assert np.allclose(np.array([s.dtheta_b_rad for s in samples]) - dth, 1e-3 * 0.0025, rtol=0, atol=1e-15)
    assert np.allclose(np.array([s.dvel_b_mps for s in samples]) - dv, 0.01 * 0.0025, rtol=0, atol=1e-13)


def test_simulation_is_deterministic_per_seed() -> None:
    sc = make_scenario("turn", duration_s=12.0)
    a, b, c = simulate(sc, 7), simulate(sc, 7), simulate(sc, 8)

    def stack(r: SimRun) -> np.ndarray:
        return np.array([np.r_[s.dtheta_b_rad, s.dvel_b_mps] for s in r.imu])

    def gps(r: SimRun) -> np.ndarray:
        return np.array([[f.lat_rad, f.lon_rad, f.alt_m, *f.vel_n_mps] for _, f in r.gps])

    assert np.array_equal(stack(a), stack(b)) and np.array_equal(gps(a), gps(b))
    for x, y in zip(a.frames, b.frames, strict=True):
        assert np.array_equal(x.uv, y.uv) and np.array_equal(x.ids, y.ids)
    assert np.array_equal(a.landmarks_ecef, b.landmarks_ecef)
    assert not np.array_equal(stack(a), stack(c)) and not np.array_equal(gps(a), gps(c))
    assert not np.array_equal(a.frames[50].uv, c.frames[50].uv)
    assert not np.array_equal(a.imu_sim.gyro_bias_rps, c.imu_sim.gyro_bias_rps)


# ---------------------------------------------------------------- GPS


def test_gps_noise_statistics(paper: Truth) -> None:
    fixes = GpsSim(GpsModel(rate_hz=50.0), _gen(9)).fixes(paper, 0.0, 60.0)
    n = len(fixes)
    assert n == 3001
    s = paper.state(np.array([f.time_s for _, f in fixes]))
    dp = np.array(
        [
            earth.ned_offset(f.lat_rad, f.lon_rad, f.alt_m, s.lat_rad[j], s.lon_rad[j], s.alt_m[j])
            for j, (_, f) in enumerate(fixes)
        ]
    )
    dv = np.array([f.vel_n_mps for _, f in fixes]) - s.vel_n_mps
    for err, sigma in [(dp, [3.7, 3.7, 1.0]), (dv, [0.1] * 3)]:
        assert np.all(np.abs(err.mean(0)) < 5 * np.array(sigma) / math.sqrt(n))
        assert np.all(np.abs(err.std(0) / sigma - 1) < 5 / math.sqrt(2 * n))
    f = fixes[0][1]
    assert (f.h_acc_m, f.v_acc_m, f.vel_acc_mps, f.fix_type, f.num_sats) == (3.7, 1.0, 0.1, 3, 12)


def test_gps_lever_arm_latency_and_flags(turn: Truth) -> None:
    lever = np.array([1.0, -0.5, 0.3])
    model = GpsModel(
        rate_hz=1000.0, sigma_ne_m=0.0, sigma_d_m=0.0, sigma_vel_mps=0.0, latency_s=0.15, lever_arm_b_m=tuple(lever)
    )  # type: ignore[arg-type]
    fixes = GpsSim(model, _gen(0)).fixes(turn, 25.0, 25.002)
    assert [a for a, _ in fixes] == pytest.approx([25.15, 25.151, 25.152], abs=1e-12)
    s = turn.state(np.array([25.001]))
    f0, f1, f2 = (f for _, f in fixes)
    off = earth.ned_offset(f1.lat_rad, f1.lon_rad, f1.alt_m, s.lat_rad[0], s.lon_rad[0], s.alt_m[0])
    assert np.allclose(off, s.C_b_n[0] @ lever, atol=1e-6)
    # Velocity of the antenna = d/dt of its position (the yaw rate puts 0.1 m/s into ω × lever).
    fd = (
        earth.ned_offset(f2.lat_rad, f2.lon_rad, f2.alt_m, f1.lat_rad, f1.lon_rad, f1.alt_m)
        - earth.ned_offset(f0.lat_rad, f0.lon_rad, f0.alt_m, f1.lat_rad, f1.lon_rad, f1.alt_m)
    ) / 0.002
    assert np.allclose(f1.vel_n_mps, fd, atol=1e-5)
    assert np.abs(f1.vel_n_mps - s.vel_n_mps[0]).max() > 0.03
    plain = GpsSim(dataclasses.replace(model, report_accuracy=False, vertical_velocity=False), _gen(0))
    g = plain.fixes(turn, 25.0, 25.0)[0][1]
    assert not g.has_vel_d and g.h_acc_m is None and g.v_acc_m is None and g.vel_acc_mps is None


# ---------------------------------------------------------------- camera


def _place(truth_state, cam: CameraModel, body_points: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """ECEF of points given in body axes from the camera centre, through pymap3d's exact NED conversion."""
    lat, lon, alt = float(truth_state.lat_rad[0]), float(truth_state.lon_rad[0]), float(truth_state.alt_m[0])
    C = truth_state.C_b_n[0]
    out = []
    for p in body_points:
        geod = earth.ned_to_geodetic(C @ (np.array(cam.lever_arm_b_m) + p), lat, lon, alt)
        out.append(earth.geodetic_to_ecef(*geod))
    return np.array(out)


def test_projection_geometry_and_fov_culling(turn: Truth) -> None:
    cam = CameraModel()
    s = turn.state(np.array([25.0]))  # banked and turning: a non-trivial C_b_n
    t19, t21 = math.tan(math.radians(19.0)), math.tan(math.radians(21.0))
    body = np.array(
        [
            [100.0, 10.0, -5.0],  # u = y/x, v = z/x for the nose camera
            [50.0, 50.0 * t19, 0.0],  # inside the 40° horizontal field of view
            [50.0, -50.0 * t21, 0.0],  # outside it
            [50.0, 0.0, 50.0 * math.tan(math.radians(16.0))],  # outside the 30.5° vertical one
            [-50.0, 1.0, 1.0],  # behind
            [0.5, 0.0, 0.0],  # closer than 1 m
            [299.0, 0.0, 0.0],  # in range
            [301.0, 0.0, 0.0],  # out of range
        ]
    )
    idx, uv = project(s, _place(s, cam, body), cam)
    assert list(idx) == [0, 1, 6]
    assert np.allclose(uv, [[0.1, -0.05], [t19, 0.0], [0.0, 0.0]], atol=1e-9)
    assert cam.fx_px == pytest.approx(320.0 / math.tan(math.radians(20.0))) and cam.fy_px == cam.fx_px
    assert (cam.cx_px, cam.cy_px) == (320.0, 240.0)


def test_noiseless_frames_reproject_exactly(paper: Truth, paper_landmarks: np.ndarray) -> None:
    cam = CameraModel(pixel_sigma=0.0)
    sim = CameraSim(cam, paper_landmarks, _gen(0))
    frames = sim.frames(paper, 0.0, 60.0)
    s = paper.state(np.array([f.time_s for f in frames]))
    for k in range(0, len(frames), 37):
        f, sk = frames[k], s.at(k)
        idx, uv = project(sk, paper_landmarks, cam)
        assert np.array_equal(f.ids, idx) and np.allclose(f.uv, uv, rtol=0, atol=1e-15)
        x = camera_points(sk, paper_landmarks[f.ids], cam)
        back = np.column_stack([f.uv * x[:, 2:], x[:, 2]])  # depth · (u, v, 1)
        C_e_c = cam.C_b_c @ sk.C_b_n[0].T @ earth.C_n_e(sk.lat_rad[0], sk.lon_rad[0]).T
        p_cam = paper_landmarks[f.ids] - x @ C_e_c  # rows: X_e − C_c_e x_c
        assert np.allclose(back, x, atol=1e-9) and np.ptp(p_cam, axis=0).max() < 1e-6
        px = f.uv * cam.fx_px + [cam.cx_px, cam.cy_px]
        assert np.all((px >= 0) & (px < [cam.width_px, cam.height_px]))
        assert f.sigma_norm == 0.0 and f.camera_id == 0


def test_track_counts_ids_and_noise_on_paper_scenario(paper: Truth, paper_landmarks: np.ndarray) -> None:
    cam = CameraModel()
    frames = CameraSim(cam, paper_landmarks, _gen(1)).frames(paper, 0.0, 60.0)
    counts = np.array([len(f.ids) for f in frames])
    assert counts.min() >= 20 and 30 <= counts.mean() <= 120
    res = []
    s = paper.state(np.array([f.time_s for f in frames]))
    for k, f in enumerate(frames):
        assert len(np.unique(f.ids)) == len(f.ids) and f.ids.dtype == np.int64
        assert f.sigma_norm == pytest.approx(2.0 / cam.fx_px)
        idx, uv = project(s.at(k), paper_landmarks, cam)
        assert np.array_equal(f.ids, idx)  # ids are landmark indices, stable across frames
        res.append((f.uv - uv) * cam.fx_px)
        if k:
            common = np.intersect1d(f.ids, frames[k - 1].ids)
            assert len(common) >= 0.8 * len(frames[k - 1].ids)
    res_all = np.concatenate(res)
    assert abs(res_all.std() / 2.0 - 1) < 5 / math.sqrt(2 * res_all.size)


def test_outliers_and_track_renewal(paper: Truth, paper_landmarks: np.ndarray) -> None:
    M = len(paper_landmarks)
    cam = CameraModel(pixel_sigma=0.0, outlier_fraction=0.25, max_track_frames=5)
    frames = CameraSim(cam, paper_landmarks, _gen(2)).frames(paper, 0.0, 20.0)
    s = paper.state(np.array([f.time_s for f in frames]))
    runs: dict[int, int] = {}
    for k, f in enumerate(frames):
        idx, uv = project(s.at(k), paper_landmarks, cam)
        assert np.array_equal(f.ids % M, idx)
        moved = np.linalg.norm(f.uv - uv, axis=1) > 1e-12
        assert moved.sum() == round(0.25 * len(idx))
        runs = {i: runs.get(i, 0) + 1 for i in f.ids.tolist()}  # consecutive frames per id
        assert max(runs.values()) <= 5
    assert max(runs.values()) == 5 and max(f.ids.max() for f in frames) > 10 * M


def test_landmark_walls(paper: Truth, paper_landmarks: np.ndarray) -> None:
    geod = np.array([earth.ecef_to_geodetic(p) for p in paper_landmarks])
    h = geod[:, 2] - (50.0 - 50.0)
    assert h.min() >= 19.0 and h.max() <= 81.0
    ned = np.array([earth.geodetic_to_ned(*g, *(math.radians(30.0), math.radians(114.0), 50.0)) for g in geod])
    course = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0))])
    along, across = ned[:, :2] @ course, ned[:, :2] @ np.array([-course[1], course[0]])
    assert np.all(np.abs(np.abs(across) - 12.0) <= 0.5 + math.sqrt(0.75) + 1e-3)  # ±1 m jitter in N and E
    assert along.min() < 1.0 and along.max() > 660.0 + 390.0


def test_scenarios() -> None:
    p = make_scenario("paper")
    assert p.imu.gyro_bias_rps == (1e-3,) * 3 and p.imu.accel_bias_mps2 == (9.80665e-3,) * 3
    assert (p.imu.rate_hz, p.gps.rate_hz, p.camera.rate_hz, p.camera.hfov_deg) == (100.0, 1.0, 10.0, 40.0)
    t = make_scenario("turn", duration_s=20.0, imu={"rate_hz": 400.0}, gps=GpsModel(rate_hz=5.0))
    assert t.imu.gyro_bias_rps is None and t.imu.rate_hz == 400.0 and t.gps.rate_hz == 5.0
    assert t.trajectory.duration_s == 20.0 and t.trajectory.name == "turn"
    run = simulate(make_scenario("paper", duration_s=3.0), 1, camera=False)
    assert len(run.imu) == 300 and len(run.gps) == 4 and run.frames == [] and run.landmarks_ecef.shape == (0, 3)
    assert np.array_equal(run.imu_sim.gyro_bias_rps, [1e-3] * 3)
    with pytest.raises(TypeError):
        make_scenario("paper", wind=3.0)


def test_reacquired_track_gets_a_new_id_only_with_max_track_frames(paper: Truth, paper_landmarks: np.ndarray) -> None:
    here, away = paper.state(np.array([20.0])), paper.state(np.array([59.0]))
    for limit in (None, 100):
        sim = CameraSim(CameraModel(max_track_frames=limit), paper_landmarks, _gen(4))
        first, gone, again = sim.frame(here, 0), sim.frame(away, 1), sim.frame(here, 2)
        assert np.array_equal(first.ids % len(paper_landmarks), again.ids % len(paper_landmarks))
        assert len(np.intersect1d(first.ids % len(paper_landmarks), gone.ids)) == 0
        assert np.array_equal(first.ids, again.ids) == (limit is None)
