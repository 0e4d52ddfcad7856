"""Soak (bench/soak.py): a long 400 Hz flight with vision through the live chain, as separate processes on loopback.

In CI a reduced flight: 1.5 simulated minutes at 400 Hz with ideal tracks at 2× real time (in the live group, one
at a time, beside the in-process tests), over UDP when the kernel grants the service its 4 MiB receive buffer
(net.core.rmem_max ≥ 4 MiB: 12 s of stall at 2×), else over TCP (loopback TCP buffers megabytes; the kernel
default's 256 datagrams hold 0.3 s at 2×, less than other tests beside this one can stall the service).
The hour is marked slow. The criteria
that depend on how much CPU the machine leaves the service (tracks superseded by the next one, the autopilot
receiving outputs before it stops listening) are looser in CI. And the checks themselves, on made-up flights:
each one fails on the fault it is there for (an RSS leak, a counter that grows, a buffer over its cap, a replay
that differs, a lost datagram).
"""

from __future__ import annotations

import copy
import importlib.util
import re
import sys
from pathlib import Path

import pytest

from companion.onboard.recording_channels import recorded_outputs

pytestmark = pytest.mark.live  # every test here flies the live chain: the serial group

ROOT = Path(__file__).resolve().parents[1]
RMEM_MAX = Path("/proc/sys/net/core/rmem_max")
CI_LINK = "udp" if RMEM_MAX.exists() and int(RMEM_MAX.read_text()) >= 4 * 1024 * 1024 else "tcp"
# 2×: at 400 Hz the service needs about half a core per unit of speed-up; at 4× it needed the whole of one, so with
# the in-process tests on the other core it was starved (948 of 1,200 track messages superseded, 19 lost in Zenoh).
CI = {"minutes": 1.5, "imu_rate_hz": 400.0, "speedup": 2.0, "link": CI_LINK, "warmup_frac": 0.25, "seed": 2}
# Load-independent criteria: every one of bench/soak.py's checks but these must pass in CI as well.
LOAD_DEPENDENT = {"tracks_superseded", "tracks_clean", "statustext", "rates_received", "vision", "counter_names"}
# Counters a starved service starts late in CI (a clean-clone run counted tracks.gap after warm-up): the track
# silences tracks_clean is about. Any other new name after warm-up still fails.
LOAD_LATE_NAMES = {"tracks.gap", "tracks.silent", "tracks.time_far"}


def _soak():
    mod = sys.modules.get("bench_soak")
    if mod is None:
        spec = importlib.util.spec_from_file_location("bench_soak", ROOT / "bench" / "soak.py")
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules["bench_soak"] = mod  # before exec: dataclasses looks the module up
        spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def short(tmp_path_factory) -> dict:
    soak = _soak()
    return soak.soak(tmp_path_factory.mktemp("soak"), soak.Flight(**CI))


def assert_soak(res: dict) -> None:
    """Every load-independent check of bench/soak.py, and looser versions of the load-dependent ones."""
    failed = {k: c for k, c in res["checks"].items() if not c["ok"] and k not in LOAD_DEPENDENT}
    assert not failed, {k: (c["what"], str(c["detail"])[:300]) for k, c in failed.items()}
    soak = _soak()
    late = {k for k in res["buffers"]["new_counter_names_after_warmup"]
            if not soak.LATE_NAMES.match(k.removeprefix("nav."))}  # fmt: skip
    assert late <= LOAD_LATE_NAMES, late
    s, h = res["score"], res["health"]
    svc, nav = h["service"], h["navigator"]
    minutes = res["args"]["minutes"]
    # A starved service lets track messages be superseded (latest wins: a silence of a second or two, counted and
    # announced) or, once it is 2 s of sensor time behind, dropped as too far from IMU time; never undecodable ones.
    pub = s["camera"]["published"]
    assert svc.get("tracks.superseded", 0) + svc.get("tracks.time_far", 0) <= 0.3 * pub, svc
    tracks = {k for k in svc if k.startswith("tracks.")}
    assert tracks <= {"tracks.received", "tracks.superseded", "tracks.time_far", "tracks.gap", "tracks.silent"}, svc
    texts = [t for t in res["statustext"] if not re.match(r"companion: (initialized|vision fusing|origin |autopilot "
             r"link up again|GPS (position|velocity) rejected|camera tracks|vision lost)", t)]  # fmt: skip
    assert not texts, texts
    assert s["rates_hz"]["ATTITUDE"] == pytest.approx(50.0, rel=0.02)
    assert s["rates_hz"]["VISION_POSITION_ESTIMATE"] == pytest.approx(30.0, rel=0.02)
    assert nav["vision.fused"] >= 0.4 * 60.0 * minutes
    a = s["attitude"]
    assert a["roll_rms_deg"] <= 0.3 and a["pitch_rms_deg"] <= 0.3 and a["yaw_rms_deg"] <= 0.4, a


def test_short_soak_checks(short: dict) -> None:
    assert_soak(short)
    # RSS: the hour's 5 MB scaled to the 1.1 minutes after warm-up is 0.1 MB, below the ±0.6 MB RSS moves between
    # short runs (allocator arenas); bench/soak.py's 1 MB floor applies instead (a leak of 40 MB/h or more shows).
    assert short["rss"]["limit_mb"] == 1.0
    assert short["rss"]["shmem"]["peak_mb"] <= 1.0  # zenoh.shared_memory off: no pool of the simulator's mapped
    if CI_LINK == "udp":
        assert short["checks"]["udp_drops"]["ok"], short["checks"]["udp_drops"]


def test_short_soak_replay_identical(short: dict) -> None:
    """The replay (``companion replay REC --out``) reproduces every output sent live."""
    live = list(recorded_outputs(Path(short["recordings"][0])))
    assert len(live) > 0.9 * 80 * 60 * CI["minutes"]  # ATTITUDE 50 Hz + VISION_POSITION_ESTIMATE 30 Hz
    assert list(recorded_outputs(Path(short["replay"]["file"]))) == live


def test_short_soak_queues_reported_and_bounded(short: dict) -> None:
    b = short["buffers"]
    q, caps = b["queues_max_after_warmup"], _soak().queue_caps()
    assert set(caps) <= set(q)
    assert all(q[k] <= caps[k] for k in caps), (q, caps)
    assert q["clock_offsets"] == caps["clock_offsets"] and q["imu_rx_wall"] == caps["imu_rx_wall"]  # full, capped


@pytest.mark.slow
def test_soak_one_hour(tmp_path: Path) -> None:
    """The soak: one simulated hour at 400 Hz with vision, every check of bench/soak.py (`make soak` runs
    it at 8× over UDP and prints the table); at 4× here, beside other tests."""
    soak = _soak()
    res = soak.soak(tmp_path, soak.Flight(60.0, 400.0, speedup=4.0, link=CI_LINK, seed=1))
    assert_soak(res)  # RSS: VmRSS growth ≤ 4.5 MB over the 54 minutes after warm-up; RssShmem ≤ 1 MB


# ---- the checks can fail: made-up flights, clean and then with one fault each ----------------------------------
DURATION, WARMUP = 600.0, 60.0


def _outputs(end_s: float = DURATION) -> list[tuple[str, tuple]]:
    att = [("ATTITUDE", (k * 20, 0.1, 0.2)) for k in range(round(end_s * 50))]  # time_boot_ms first
    vpe = [("VISION_POSITION_ESTIMATE", (round(k * 1e6 / 30), 1.0)) for k in range(round(end_s * 30))]  # usec
    return sorted(att + vpe, key=lambda o: o[1][0] * (1e-3 if o[0] == "ATTITUDE" else 1e-6))


def _health(t: float, extra: dict | None = None, queues: dict | None = None) -> dict:
    n = round(t * 400)
    return {
        "service": {"rx.RAW_IMU": n, "rx.GPS_RAW_INT": round(t), "tracks.received": round(t * 10)} | (extra or {}),
        "navigator": {"imu.received": n, "gps.received": round(t), "filter.initialized": 1},
        "aid_sources": {"gps_pos": {"time_s": t}},
        "queues": {"nav.pending": 0, "clock_offsets": min(n, 4096), "imu_rx_wall": min(n, 512)} | (queues or {}),
    }


def _clean() -> dict:
    soak = _soak()
    n_imu, n_gps, n_tracks = round(DURATION * 400), round(DURATION), round(DURATION * 10)
    samples = [{"wall": t / 4, "sim": t, "rss": 150_000, "cpu": t / 40, "anon": 88_000, "file": 62_000, "shmem": 0}
               for t in range(0, round(DURATION) + 1, 5)]  # fmt: skip
    out = _outputs()
    return {
        "args": {"minutes": DURATION / 60.0, "link": "udp", "warmup_s": WARMUP},
        "exit": {"sitl": 0, "companion": 0},
        "drained_before_stop": True,
        "recordings": ["flight.mcap"],
        "score": {
            "duration_s": DURATION,
            "sent": {"RAW_IMU": n_imu, "GPS_RAW_INT": n_gps},
            "camera": {"published": n_tracks},
            "rates_hz": {"ATTITUDE": 50.0, "VISION_POSITION_ESTIMATE": 30.0},
        },
        "statustext": {"companion: initialized from GPS": 1, "companion: vision fusing": 1},
        "health": {
            "service": {"rx.RAW_IMU": n_imu, "rx.GPS_RAW_INT": n_gps, "tracks.received": n_tracks, "imu.stalled": 1},
            "navigator": {"imu.received": n_imu, "gps.received": n_gps, "filter.initialized": 1, "vision.fused": 500},
            "reset_counter": 0,
            "link": {
                "rcvbuf_bytes": 8 << 20,
                "rcvbuf_requested_bytes": 4 << 20,
                "rcvbuf_capped": False,
                "udp_drops": 0,
            },
        },
        "rss": soak.rss_summary(samples, WARMUP, DURATION, 140_000, 150_000, 1.0),
        "outputs": soak.compare_outputs(iter(out), iter(list(out)), WARMUP),
        "buffers": soak.buffer_growth([_health(t) for t in range(1, round(DURATION) + 1)], WARMUP),
    }


def _failed(res: dict) -> set[str]:
    return {k for k, c in _soak().checks(res, DURATION).items() if not c["ok"]}


def test_checks_pass_a_clean_flight() -> None:
    assert _failed(_clean()) == set()


def test_checks_fail_an_rss_leak() -> None:
    soak, res = _soak(), _clean()
    leak = [{"wall": t / 4, "sim": t, "rss": 150_000 + 2 * t, "cpu": t / 40, "anon": 88_000 + 2 * t, "file": 62_000,
             "shmem": 0} for t in range(0, round(DURATION) + 1, 5)]  # fmt: skip  # 2 kB per sim s: 7 MB/h
    res["rss"] = soak.rss_summary(leak, WARMUP, DURATION, 140_000, 151_200, 1.0)
    assert res["rss"]["rss"]["growth_mb"] == pytest.approx(2 * (DURATION - WARMUP) / 1024)
    assert _failed(res) == {"rss"}
    res["rss"] = soak.rss_summary(leak, WARMUP, DURATION, 140_000, 151_200, 1.2)  # the floor alone lets it through
    assert _failed(res) == set()


def test_checks_fail_a_mapped_shared_memory_pool() -> None:
    soak, res = _soak(), _clean()
    pool = [{"wall": t / 4, "sim": t, "rss": 150_000 + (17_700 if t > 300 else 0), "cpu": 0.0, "anon": 88_000,
             "file": 62_000, "shmem": 17_700 if t > 300 else 0} for t in range(0, round(DURATION) + 1, 5)]  # fmt: skip
    res["rss"] = soak.rss_summary(pool, WARMUP, DURATION, 140_000, 167_700, 1.0)
    assert _failed(res) == {"rss", "shmem"}  # on VmRSS itself: the pool counts


def test_checks_fail_a_counter_that_appears_and_a_buffer_over_its_cap() -> None:
    soak, res = _soak(), _clean()
    series = [_health(t, {"imu.gap": 1} if t > 300 else None) for t in range(1, round(DURATION) + 1)]
    res["buffers"] = soak.buffer_growth(series, WARMUP)
    assert res["buffers"]["new_counter_names_after_warmup"] == ["imu.gap"]
    assert _failed(res) == {"counter_names"}
    series = [_health(t, queues={"nav.statuses": 1025 if t > 300 else 0}) for t in range(1, round(DURATION) + 1)]
    res["buffers"] = soak.buffer_growth(series, WARMUP)
    assert _failed(res) == {"buffers"}


def test_checks_fail_error_counters_and_lost_samples() -> None:
    res = _clean()
    res["health"]["navigator"]["imu.gap"] = 1
    assert _failed(res) == {"no_errors"}
    res = _clean()
    res["health"]["service"]["rx.RAW_IMU"] -= 3  # the kernel dropped three datagrams
    res["health"]["navigator"]["imu.received"] -= 3
    res["health"]["link"]["udp_drops"] = 3
    assert _failed(res) == {"imu_received", "udp_drops"}
    res = _clean()
    res["health"]["link"]["rcvbuf_capped"] = True
    assert _failed(res) == {"udp_drops"}


def test_checks_fail_a_replay_that_differs() -> None:
    soak, res = _soak(), _clean()
    live = _outputs()
    other = copy.deepcopy(live)
    other[1000] = (other[1000][0], (other[1000][1][0], 0.1000001, 0.2))
    res["outputs"] = soak.compare_outputs(iter(live), iter(other), WARMUP)
    assert res["outputs"]["mismatches"] == 1 and res["outputs"]["first_mismatch"]["index"] == 1001
    assert _failed(res) == {"replay"}
    res["outputs"] = soak.compare_outputs(iter(live), iter(live[:-1]), WARMUP)  # one output short
    assert _failed(res) == {"replay"}


def test_checks_fail_outputs_off_their_rates() -> None:
    soak, res = _soak(), _clean()
    live = [o for i, o in enumerate(_outputs()) if not (o[0] == "ATTITUDE" and i % 500 == 7)]  # a few ATTITUDE lost
    res["outputs"] = soak.compare_outputs(iter(live), iter(live), WARMUP)
    assert _failed(res) == {"rates_sent"}
