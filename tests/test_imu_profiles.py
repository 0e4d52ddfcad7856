"""IMU profiles: the table, ``[filter.imu] profile`` with explicit overrides, ``install-systemd --profile``, the
simulator flying a profile, and the default (pixhawk) profile on the real ArduCopter flight."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest

from companion.nav.config import FilterConfig, apply_imu_profile
from companion.nav.imu_profiles import DEFAULT_PROFILE, PROFILES, profile
from companion.onboard.config import ConfigError, as_json, config_from_dict, load_config
from companion.onboard.config_schema import problem
from sitl.scenarios import make_scenario

from .conftest import shared_data
from .e2e_util import BIN

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("gyro_noise_rps_per_sqrt_hz", "accel_noise_mps2_per_sqrt_hz", "gyro_bias_rw_rps_per_sqrt_s",
        "accel_bias_rw_mps2_per_sqrt_s")  # fmt: skip


def _imu(cfg) -> dict[str, float]:
    f = cfg.filter if hasattr(cfg, "filter") else cfg
    return {**{k: getattr(f.imu, k) for k in KEYS}, "g0": f.init.gyro_bias_rps, "a0": f.init.accel_bias_mps2}


def _expected(name: str) -> dict[str, float]:
    p = profile(name)
    return {**{k: getattr(p, k) for k in KEYS}, "g0": p.gyro_bias_sigma_rps, "a0": p.accel_bias_sigma_mps2}


def test_profile_table_values_and_their_conversions() -> None:
    """Every profile is allowed by the schema; pixhawk is the EKF defaults as densities (σ·√0.01 s), paper is the
    core's defaults (what the experiment flies), and the service's default is pixhawk."""
    for name, p in PROFILES.items():
        values = {f"filter.imu.{k}": getattr(p, k) for k in KEYS}
        values["filter.init.gyro_bias_rps"] = p.gyro_bias_sigma_rps
        values["filter.init.accel_bias_mps2"] = p.accel_bias_sigma_mps2
        for key, value in values.items():
            assert value > 0 and problem(key, value) is None, (name, key, value)
        assert _imu(apply_imu_profile(FilterConfig(), name)) == _expected(name)
    px = PROFILES["pixhawk"]
    assert px.gyro_noise_rps_per_sqrt_hz == pytest.approx(0.03 * 0.1)  # EK2_GYRO_P_NSE at 100 Hz
    assert px.accel_noise_mps2_per_sqrt_hz == pytest.approx(0.35 * 0.1)  # EK3_ACC_P_NSE = EKF2_ACC_NOISE
    assert px.gyro_bias_rw_rps_per_sqrt_s == pytest.approx(1e-3 * 0.1)
    assert px.accel_bias_rw_mps2_per_sqrt_s == pytest.approx(3e-3 * 0.1)
    assert px.gyro_bias_sigma_rps == pytest.approx(math.radians(0.5))
    assert _imu(FilterConfig()) == _expected("paper") and FilterConfig().imu.profile == "paper"
    assert DEFAULT_PROFILE == "pixhawk" and _imu(load_config(None)) == _expected("pixhawk")
    assert load_config(None).filter.imu.profile == "pixhawk"
    # 117× below EK3_ACC_P_NSE was the old default; the new one is the EKF's own value
    assert load_config(None).filter.imu.accel_noise_mps2_per_sqrt_hz > 100 * 3e-4
    with pytest.raises(ValueError, match="unknown IMU profile 'nope': one of pixhawk, "):
        profile("nope")


def test_shipped_configs_select_their_profile() -> None:
    """config/companion.toml is the built-in defaults; config/arducopter_log.toml flies multirotor-vibration with
    exactly the densities it was tuned with."""
    shipped = load_config(ROOT / "config" / "companion.toml")
    assert shipped.filter.imu.profile == "pixhawk" and _imu(shipped) == _imu(load_config(None))
    log = load_config(ROOT / "config" / "arducopter_log.toml")
    assert log.filter.imu.profile == "multirotor-vibration"
    assert _imu(log) == {**_expected("paper"), "gyro_noise_rps_per_sqrt_hz": 0.01, "accel_noise_mps2_per_sqrt_hz": 0.3,
                         "gyro_bias_rw_rps_per_sqrt_s": 1e-5, "accel_bias_rw_mps2_per_sqrt_s": 1e-3}  # fmt: skip


@pytest.mark.parametrize("order", ["profile first", "profile last"])
def test_explicit_keys_override_single_values_of_the_profile(tmp_path: Path, order: str) -> None:
    lines = ['profile = "paper"', "accel_noise_mps2_per_sqrt_hz = 0.05"]
    if order == "profile last":
        lines.reverse()
    p = tmp_path / "c.toml"
    p.write_text("[filter.imu]\n" + "\n".join(lines) + "\n")
    cfg = load_config(p)
    assert cfg.filter.imu.profile == "paper"
    assert _imu(cfg) == {**_expected("paper"), "accel_noise_mps2_per_sqrt_hz": 0.05}
    # The stored table of a recording (every value explicit) gives the same configuration back.
    again = config_from_dict(json.loads(as_json(cfg)))
    assert _imu(again) == _imu(cfg) and again.filter.imu.profile == "paper"


@pytest.mark.parametrize("value", ['"nope"', "3", '"Pixhawk"'])
def test_unknown_profile_is_a_config_error_naming_the_key(tmp_path: Path, value: str) -> None:
    p = tmp_path / "c.toml"
    p.write_text(f"[filter.imu]\nprofile = {value}\n")
    with pytest.raises(ConfigError, match=r"'filter.imu.profile' must be one of pixhawk, .*multirotor-vibration"):
        load_config(p)
    with pytest.raises(ConfigError, match=r"'filter\.imu\.profile'"):
        config_from_dict({"filter": {"imu": {"profile": "nope"}}})


def _install(dest: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "companion"), "install-systemd", "--dest", str(dest), *extra],
                          capture_output=True, text=True, timeout=60)  # fmt: skip


def test_install_systemd_profile_flag(tmp_path: Path) -> None:
    """--profile NAME writes that profile into the new companion.toml (nothing else changes); an unknown name is one
    line and exit 2 with nothing written; an existing configuration is kept and the profile not applied, said so."""
    dest = tmp_path / "root"
    r = _install(dest, "--profile", "multirotor-vibration")
    assert r.returncode == 0, r.stderr
    conf = dest / "etc/companion/companion.toml"
    text, shipped = conf.read_text(), (ROOT / "config/companion.toml").read_text()
    assert text == shipped.replace('profile = "pixhawk"', 'profile = "multirotor-vibration"', 1) != shipped
    assert _imu(load_config(conf)) == _expected("multirotor-vibration")
    assert "[filter.imu] profile" in r.stdout  # the next steps name the key

    bad = tmp_path / "bad"
    r = _install(bad, "--profile", "nope")
    assert r.returncode == 2 and not bad.exists()
    assert r.stderr.strip().splitlines() == [
        "companion: error: unknown IMU profile 'nope' for --profile: one of " + ", ".join(PROFILES)
    ]

    r = _install(dest, "--profile", "paper")
    assert r.returncode == 0 and conf.read_text() == text
    assert '--profile paper not applied: set [filter.imu] profile = "paper" there' in r.stdout

    plain = tmp_path / "plain"
    assert _install(plain).returncode == 0
    assert (plain / "etc/companion/companion.toml").read_text() == shipped


def test_simulator_flies_a_profile_and_the_paper_scenario_keeps_the_paper_imu() -> None:
    """make_scenario(..., imu_profile=NAME): per-sample σ = density·√rate at the IMU rate it flies, the profile's
    bias random walks and initial bias σ (so a simulated flight matches what the filter assumes)."""
    paper = make_scenario("paper").imu
    assert (paper.gyro_noise_rps, paper.accel_noise_mps2) == (0.01, pytest.approx(0.1 * 9.80665e-3))
    assert paper.gyro_bias_rps == (1e-3,) * 3 and paper.gyro_bias_rw_rps_per_sqrt_s == 0.0
    for rate in (100.0, 400.0):
        m = make_scenario("turn", imu={"rate_hz": rate}, imu_profile="pixhawk").imu
        px = PROFILES["pixhawk"]
        assert m.rate_hz == rate
        assert m.gyro_noise_rps == pytest.approx(px.gyro_noise_rps_per_sqrt_hz * math.sqrt(rate))
        assert m.accel_noise_mps2 == pytest.approx(px.accel_noise_mps2_per_sqrt_hz * math.sqrt(rate))
        assert m.gyro_bias_rw_rps_per_sqrt_s == px.gyro_bias_rw_rps_per_sqrt_s
        assert m.accel_bias_sigma_mps2 == px.accel_bias_sigma_mps2 and m.gyro_bias_rps is None
    with pytest.raises(ValueError, match="unknown IMU profile"):
        make_scenario("turn", imu_profile="nope")


@pytest.fixture(scope="module")
def real_default_replay():
    from companion.record.replay import Replayer

    path = shared_data("mavlink", "arducopter_real_log171.bin")
    return Replayer(load_config(None), progress=False).run(path)


def _figures(res) -> tuple[dict[str, float], dict[str, tuple[int, int]]]:
    """Attitude vs ATT (45 s after the heading was known to 238 s; the log ends in a crash at 239 s) and, per GPS
    source, (gated, considered) up to the same 238 s."""
    from companion.record.replay import reference_difference

    d = reference_difference(res, "autopilot ATT", 45.0, 238.0)
    assert d is not None and d["n"] > 1000
    gated = {}
    for src in ("gps_pos", "gps_vel"):
        st = [s for s in res.statuses if s.source == src and s.time_s <= 238.0]
        gated[src] = (sum(s.reason == "gated" for s in st), len(st))
    return d, gated


def test_real_arducopter_flight_with_the_default_profile(real_default_replay) -> None:
    """The real ArduCopter flight with the built-in defaults (pixhawk, its three IMUs blended): roll and pitch
    within 1° RMS of ATT and fewer than 5% of the GPS fixes gated before the crash; yaw within 4.5° (not the 3°
    target: docs/results.md says what limits it; 5.8° without the fixes' time σ, gps.time_sd_s)."""
    d, gated = _figures(real_default_replay)
    assert d["roll_rms_deg"] < 1.0 and d["pitch_rms_deg"] < 1.0, d
    assert d["yaw_rms_deg"] < 4.5, d
    for src, (n_gated, n) in gated.items():
        assert n > 700 and n_gated < 0.05 * n, (src, n_gated, n)


def test_real_arducopter_flight_first_imu_alone_misses_the_roll_target() -> None:
    """The cause of the roll figure: the log's first IMU alone (``--imu-instance 0``), whose x gyro aliases the
    airframe's vibration, leaves roll near 2° RMS from ATT (its 20 s of drift at 160-180 s)."""
    from companion.record.replay import Replayer

    res = Replayer(load_config(None), progress=False, imu_instance=0).run(
        shared_data("mavlink", "arducopter_real_log171.bin")
    )
    d, _ = _figures(res)
    assert d["roll_rms_deg"] > 1.5, d


@pytest.mark.xfail(strict=True, reason="yaw 4.2° RMS vs ATT with the defaults, no compass (docs/results.md)")
def test_real_arducopter_flight_meets_the_yaw_target(real_default_replay) -> None:
    d, _ = _figures(real_default_replay)
    assert d["yaw_rms_deg"] < 3.0, d
