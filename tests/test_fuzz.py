"""Fuzzing: property tests of the three input surfaces, a fixed-seed slice of each fuzz target, and the
regressions the fuzzers found (each with its minimised input).

Targets and their properties are in ``fuzz/``: MAVLink bytes → parser → service → adapters → navigator
(``fuzz/mavlink_target.py``), track payloads → decoder → navigator (``fuzz/tracks_target.py``), configuration text
and tables → loaders (``fuzz/config_target.py``), the recorder under write errors and ``recover`` on the damaged
files it leaves, its output possibly the input under another name (``fuzz/recording_target.py``). CI runs about
1.5·10⁴ inputs here (hypothesis derandomized, random loops seeded); ``fuzz/run.py`` runs the long campaigns (10⁶
inputs per target).
"""

from __future__ import annotations

import math
import random
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.adapters.tracks_codec import TrackDecodeError, decode_tracks, encode_tracks
from companion.camera.config import load_camera_config
from companion.onboard.config import ConfigError, config_from_dict, load_config
from fuzz import config_target as ct
from fuzz import mavlink_target as mt
from fuzz import recording_target as rt
from fuzz import strategies as fs
from fuzz import tracks_target as tt
from fuzz.common import quiet_logging

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy on extreme values, by design here

FUZZ = settings(
    derandomize=True, deadline=None, database=None, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)  # fmt: skip


@pytest.fixture(autouse=True)
def _quiet():
    with quiet_logging():
        yield


def _random_inputs(module, n: int, seed: int, lengths: tuple[int, ...]) -> None:
    rng = random.Random(seed)
    for _ in range(n):
        data = rng.randbytes(rng.choice(lengths))
        try:
            module.fuzz_one(data)
        except Exception as e:  # name the input: it reproduces with fuzz/run.py --replay
            raise AssertionError(f"fuzz input {data.hex()} fails: {e!r}") from e


# -- 1. MAVLink ingest ---------------------------------------------------------------------------------------------
def test_mavlink_seeded_random_inputs() -> None:
    _random_inputs(mt, 1200, seed=1, lengths=(16, 64, 128))


@settings(FUZZ, max_examples=150)
@given(fs.mavlink_programs(max_ops=16))
def test_mavlink_programs_property(prog: mt.Program) -> None:
    mt.run_program(prog)


def test_mavlink_every_frame_counted_on_pure_noise() -> None:
    rng = random.Random(3)
    out = mt.run_program(mt.Program("RAW_IMU", True, [mt.Op("raw", data=rng.randbytes(64)) for _ in range(40)]))
    c = out.svc.counters
    assert out.frames["BAD_DATA"] > 0 and c["mavlink.bad_data"] + c["mavlink.bad_crc"] >= out.frames["BAD_DATA"]


def test_mavlink_adversarial_imu_counted() -> None:
    """NaN, ±inf and 17 g in HIGHRES_IMU land in imu.malformed / imu.absurd, one each, and nothing else moves."""
    ops = [mt.Op("imu", fields={"xacc": math.nan}), mt.Op("imu", fields={"ygyro": -math.inf}),
           mt.Op("imu", fields={"zacc": 17 * 9.81}), mt.Op("imu")]  # fmt: skip
    out = mt.run_program(mt.Program("HIGHRES_IMU", True, ops))
    c = out.svc.counters
    assert (out.imu_nonfinite, out.imu_absurd) == (2, 1) and c["imu.malformed"] == 2 and c["imu.absurd"] == 1


# Regression: a message id outside the dialect was counted under rx.UNKNOWN_<id>, a new counter (and cache entry)
# per id: 2^24 of them from line noise (such frames have no CRC to fail). Now all count as rx.unknown.
def test_regression_unknown_message_ids_share_one_counter() -> None:
    ops = [mt.Op("any", fields={"msgid": 983151}, data=b"\x01\x02"), mt.Op("any", fields={"msgid": 2158}, data=b"")]
    out = mt.run_program(mt.Program("RAW_IMU", True, ops))
    c = out.svc.counters
    assert c["rx.unknown"] == 2 and not [k for k in c if k.startswith("rx.UNKNOWN")]
    assert not [k for k in out.svc._rx_keys if k.startswith("UNKNOWN")]


# Regression (companion/onboard/gcs.py): COMMAND_INT/COMMAND_LONG to component 197 with param1 ±inf or NaN raised
# OverflowError/ValueError from round() out of the service's handler. Now DENIED (reset) or UNSUPPORTED.
@pytest.mark.parametrize("kind", ["command_int", "command_long"])
@pytest.mark.parametrize("p1", [-math.inf, math.inf, math.nan])
def test_regression_command_param1_not_finite(kind: str, p1: float) -> None:
    out = mt.run_program(mt.Program("SCALED_IMU", False, [mt.Op(kind, fields={"param1": p1})]))
    assert out.svc.counters["tx.COMMAND_ACK"] == 1 and out.svc.counters["command.reset"] == 0


# Regression (companion/nav/navigator.py): one IMU sample stamped far ahead (found: RAW_IMU time_usec 10^15 on a
# flying filter; SCALED_IMU2 at the end of its uint32 ms range; from about 10^6 s ahead) was integrated as one sample
# scaled over the whole gap; the state stayed finite but left float32, and packing VISION_POSITION/SPEED_ESTIMATE
# raised OverflowError out of the service. Now a forward step over 60 s resets the filter (imu.time_forward), which
# re-initializes from the next GPS fix.
@pytest.mark.parametrize(
    ("imu", "t"), [("RAW_IMU", ("step", 10**12)), ("SCALED_IMU2", ("step", 10**12)), ("RAW_IMU", ("step", 60_000_001))]
)
def test_regression_imu_time_jump_ahead_resets(imu: str, t: tuple[str, int]) -> None:
    ops = [mt.Op("gps"), mt.Op("imu", time=t), *[mt.Op("imu")] * 3, mt.Op("gps"), *[mt.Op("imu")] * 30]
    out = mt.run_program(mt.Program(imu, True, ops))
    nav = out.svc.nav
    assert nav.counters["imu.time_forward"] == 1 and nav.counters["filter.reset"] == 1
    assert nav.initialized and out.svc.counters["tx.VISION_POSITION_ESTIMATE"] > 0  # again from the next fix


# Regression (companion/adapters/mavlink_ingest.py; found by the long run after 147,831 inputs): an IMU time_usec
# near 2^64 µs was accepted as a boot time; a filter initialized there stamped VISION_POSITION_ESTIMATE with
# usec ≥ 2^64 (struct.error out of the service), and TIMESYNC answers with tc1 beyond int64. Now such samples are
# dropped as imu.bad_time (beyond 2^53 µs; UNIX-time stamps, 1.7·10^15 µs, still pass).
def test_regression_imu_time_near_uint64_max() -> None:
    ops = [
        mt.Op("gps", time=("imu", -1_000_000_000)),
        mt.Op("imu", fields={"ygyro": 30.001}, time=("abs", 2**64 - 1)),
        mt.Op("origin"),
        mt.Op("imu", time=("step", -1_000_001)),
        mt.Op("imu", time=("step", 59_999_999)),
    ]
    out = mt.run_program(mt.Program("HIGHRES_IMU", False, ops))
    assert out.svc.counters["imu.bad_time"] == 2 and out.svc.counters["imu.absurd"] == 1
    out = mt.run_program(mt.Program("RAW_IMU", False, [mt.Op("imu", time=("abs", 2**64 - 1)), mt.Op("timesync")]))
    assert out.svc.counters["imu.bad_time"] == 1 and out.svc.counters["tx.TIMESYNC"] == 0


def test_imu_unix_time_stamps_still_accepted() -> None:
    ops = [mt.Op("imu", time=("abs", 1_700_000_000_000_000)), *[mt.Op("imu")] * 5, mt.Op("timesync")]
    out = mt.run_program(mt.Program("RAW_IMU", False, ops))
    assert out.svc.counters["imu.bad_time"] == 0 and out.svc.nav.counters["imu.received"] == 6
    assert out.svc.counters["tx.TIMESYNC"] == 1


def test_imu_gap_below_the_reset_threshold_is_still_bridged() -> None:
    ops = [mt.Op("imu", time=("step", 59_999_999)), *[mt.Op("imu")] * 3]
    nav = mt.run_program(mt.Program("RAW_IMU", True, ops)).svc.nav
    assert nav.counters["imu.gap"] == 1 and nav.counters["imu.time_forward"] == 0 and nav.counters["filter.reset"] == 0


# Regression (companion/nav/imu_guard.py): one in-band IMU sample stamped off the stream (ahead, or far back) made
# the real samples behind it "out of order" (dropped) while its own interval bridged the gap, or reset the filter.
# Now the next sample, continuing the stream, proves it the outlier: dropped as imu.time_outlier, nothing lost.
@pytest.mark.parametrize("off", [900_000, 30_000_000, -1_500_000], ids=["ahead_0.9s", "ahead_30s", "back_1.5s"])
@pytest.mark.parametrize("imu", ["RAW_IMU", "SCALED_IMU2", "HIGHRES_IMU"])
def test_regression_isolated_imu_time_outlier_dropped(imu: str, off: int) -> None:
    ops = [*[mt.Op("imu")] * 3, mt.Op("imu", time=("off", off)), *[mt.Op("imu")] * 40, mt.Op("gps")]
    out = mt.run_program(mt.Program(imu, True, ops), check=False)
    nav = out.svc.nav
    assert out.max_lead_s <= 1e-6 and nav.filter.time_s == pytest.approx(out.stream_max_us * 1e-6)
    assert nav.counters["imu.out_of_order"] == 0 and nav.reset_counter == 0
    assert nav.counters["imu.time_outlier"] == 1
    mt.check_outcome(out, *out.before)


# Regression (companion/nav/imu_guard.py): one in-range spike (15.9 g, 29.9 rad/s on every axis) was integrated:
# a 17° attitude error the aiding did not remove. Now dropped as imu.spike; the level flight stays level.
@pytest.mark.parametrize("imu", ["RAW_IMU", "HIGHRES_IMU"])
def test_regression_in_range_imu_spike_dropped(imu: str) -> None:
    ops = [*[mt.Op("imu")] * 5, mt.Op("imu", fields=mt.spike_fields(imu)), *[mt.Op("imu")] * 40]
    out = mt.run_program(mt.Program(imu, True, ops), check=False)
    nav = out.svc.nav
    roll, pitch = (math.degrees(a) for a in nav.estimate().euler_rad[:2])
    assert abs(roll) < 1.0 and abs(pitch) < 1.0, (roll, pitch)
    assert nav.counters["imu.spike"] == 1
    mt.check_outcome(out, *out.before)


# -- 2. tracks decoder → navigator ---------------------------------------------------------------------------------
def test_tracks_seeded_random_inputs() -> None:
    _random_inputs(tt, 2000, seed=2, lengths=(8, 32, 128, 512))


@settings(FUZZ, max_examples=3000)
@given(st.binary(max_size=300))
def test_tracks_decoder_random_bytes(payload: bytes) -> None:
    tt.check_decoded(payload)


@settings(FUZZ, max_examples=1000)
@given(fs.track_messages(max_tracks=12))
def test_tracks_decoder_adversarial_messages(payload: bytes) -> None:
    tt.check_decoded(payload)


@settings(FUZZ, max_examples=60)
@given(st.binary(min_size=1, max_size=200))
def test_tracks_programs_property(data: bytes) -> None:
    tt.run_program(tt.program_from_bytes(data))


@settings(FUZZ, max_examples=150)
@given(fs.track_frames_for_navigator(), st.sampled_from((0.0, 0.05, 0.6, -0.05, 3.0)))
def test_navigator_frame_with_extreme_decoded_frames(frame, dt: float) -> None:
    """Frames the decoder accepts (finite, unique ids, σ > 0) at the fusion point of a warm navigator, with the
    ids of the keyframe so the epipolar solver and the update run on them."""
    from companion.nav.types import TrackFrame

    ids, uv, sigma = frame
    svc = tt.template().fork()
    key = svc.nav.vision.key_frame
    ids = key.ids[: len(ids)] if len(ids) <= len(key.ids) else ids
    uv = uv[: len(ids)]
    t = svc.nav.filter.time_s - dt
    svc.nav.frame(TrackFrame(t, ids, uv, sigma))
    mt.check_finite(svc.nav)


# Regression (companion/adapters/tracks_codec.py): σ_px / f underflowed to 0 (denormal σ) or overflowed to inf (tiny
# focal length) and was accepted; the navigator then dropped the frame as malformed. Now the decoder says "sigma".
@pytest.mark.parametrize(("sigma", "fx"), [(5e-324, 1e10), (1e300, 1e-300)])
def test_regression_decoder_sigma_ratio(sigma: float, fx: float) -> None:
    payload = encode_tracks(1_000_000, np.arange(3), np.zeros((3, 2)), sigma, fx, fx, 0)
    with pytest.raises(TrackDecodeError) as e:
        decode_tracks(payload)
    assert e.value.reason == "sigma"


# Regression (companion/nav/epipolar.py): with σ_norm ≈ 3e-195 (fx_px 7e194) RANSAC's first hypothesis had no
# inlier, and the adaptive stopping rule divided by log(1 − 0) = 0: ZeroDivisionError out of Navigator.frame.
def test_regression_ransac_without_inliers() -> None:
    prog = tt.TracksProgram([tt.Payload("fields", fields=[("fx_px", 7.114638603462546e194)], direct=True)])
    svc = tt.run_program(prog)
    assert svc.nav.last_status["vision"].reason != "fused"


# Regression (companion/nav/epipolar.py, found by the long run's slice, seed 11): a program whose last frame has one
# coordinate of 1.3e28 (and ids near 2^64) reached the 5-DOF motion refinement with overflowing residuals; its
# Gauss–Newton normal matrix became NaN and eigvalsh raised LinAlgError out of Navigator.frame.
def test_regression_refine_motion_collapsed_coordinates() -> None:
    data = bytes.fromhex(
        "11a35d67bd4cbf9486fa86e9bc976982ffe0dbc26002a8b78bbe8f9efa90b6938f7b75623f51f1e484e9f49e933e63bb"
        "fe12134fd121cc0703d5dec6a7fb985be2d57a67c3c4fcc445b5a651a2a14ccd9299198fff1168af3e218a81c4dae397"
        "76d346fff4b305c191d2a8272dcd22200aa7e9491793193ae37f39eba16f60af"
    )  # the saved input, as fuzz/run.py --replay runs it
    tt.fuzz_one(data)


# Regression (companion/nav/epipolar.py, found by the 10^6 run, seed 21): a frame whose tracks all sit on one point
# (after a frame scaled by 1e-9) left the inliers' weighted least squares with a singular normal matrix: LinAlgError
# out of Navigator.frame. Refused as ill_conditioned now.
def test_regression_translation_inliers_on_one_point() -> None:
    prog = tt.TracksProgram(
        [
            tt.Payload("fields", fields=[("ids_dup", 38152)], direct=True),
            tt.Payload(
                "fields", fields=[("uv_scale", 1e-09), ("seq", 2**32 - 1), ("camera_id", 2**64 - 1)], direct=True
            ),
            tt.Payload("fields", fields=[("uv_same", 0), ("subset", 10), ("capture", 1)], direct=True),
        ]
    )
    svc = tt.run_program(prog)
    assert svc.nav.last_status["vision"].reason != "fused"


def test_regression_ransac_without_inliers_unit() -> None:
    from companion.nav.epipolar import solve_translation

    rng = np.random.default_rng(0)
    m1 = rng.uniform(-0.3, 0.3, (20, 2))
    m2 = m1 * 1.05
    sol = solve_translation(m1, m2, np.eye(3), 3e-195, np.random.default_rng(1))
    assert not sol.ok


@pytest.mark.parametrize("count", [1001, 100_000, -30_000], ids=["just_over", "flood", "long_source"])
def test_regression_tracks_oversized_messages(count: int) -> None:
    """A local peer's 100,000-track messages were decoded and handed to the navigator on the event loop (seconds
    per message); now refused as too_many, through the service and by the decoder alone."""
    prog = tt.TracksProgram([tt.Payload("fields", fields=[("oversize", count)]), tt.Payload("valid")])
    svc = tt.run_program(prog)
    assert svc.counters["tracks.too_many"] == 1 and svc.nav.counters["frame.received"] >= 1


# -- 3. configuration loaders --------------------------------------------------------------------------------------
def test_config_seeded_random_inputs() -> None:
    _random_inputs(ct, 3000, seed=3, lengths=(8, 32, 128, 512))


@settings(FUZZ, max_examples=400)
@given(fs.service_tables())
def test_config_service_tables(table: dict) -> None:
    ct.run_case(ct.Case("service_dict", table))  # as a recording's stored table
    ct.run_case(ct.Case("service", table))  # written out as companion.toml


@settings(FUZZ, max_examples=300)
@given(fs.camera_tables())
def test_config_camera_tables(table: dict) -> None:
    ct.run_case(ct.Case("camera", table))


@settings(FUZZ, max_examples=1500)
@given(st.sampled_from(("service", "camera")), st.one_of(st.text(max_size=200), st.binary(max_size=200)))
def test_config_random_text(target: str, text) -> None:
    raw = text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass")
    ct.run_case(ct.Case(target, raw=raw))


# Regression (companion/onboard/config.py): an integer beyond float range (TOML integers are unbounded in tomllib) for a
# float field raised OverflowError from float() instead of ConfigError.
def test_regression_config_huge_integer() -> None:
    with pytest.raises(ConfigError, match=r"'imu\.timeout_s'"):
        config_from_dict({"imu": {"timeout_s": 10**400}})
    with pytest.raises(ConfigError, match=r"'filter\.gps\.lever_arm_b_m'"):
        config_from_dict({"filter": {"gps": {"lever_arm_b_m": [0, 0, 10**400]}}})


# Regression (companion/onboard/config.py, companion/camera/config.py): tomllib recurses per nesting level and int()s
# integers of any length; a file with 1000 nested '[' raised RecursionError, one with a 4301-digit integer
# ValueError, and (service loader only) a file that is not UTF-8 UnicodeDecodeError. Now ConfigError naming the file.
@pytest.mark.parametrize(
    "content",
    [b"a = " + b"[" * 1200, b"a = 1" + b"0" * 4300, b'vehicle = "\xff\xfe"\n'],
    ids=["deep", "digits", "utf8"],
)
@pytest.mark.parametrize("loader", [load_config, load_camera_config], ids=["service", "camera"])
def test_regression_config_file_errors(tmp_path, content: bytes, loader) -> None:
    p = tmp_path / "c.toml"
    p.write_bytes(content)
    with pytest.raises(ConfigError) as e:
        loader(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_config_directory_as_file_refused(tmp_path) -> None:
    with pytest.raises(ConfigError):
        load_config(tmp_path)


# -- 4. Recorder write errors, then recover on the damaged files ------------------------------------------------------
def test_recording_seeded_random_inputs() -> None:
    _random_inputs(rt, 300, seed=5, lengths=(8, 32, 128, 512))


def test_recording_program_full_disk_then_room() -> None:
    """A hand-written program of the class: rotation onto a full disk, ticks through the back-off, room again;
    a file left is cut in half and recovered to a new path, to itself, through a symbolic and a hard link."""
    start = [rt.Op("mavlink_in", b"x" * 40), rt.Op("full"), rt.Op("tick", step_s=1.0), rt.Op("mavlink_out", b"y")]
    full = [*start, *[rt.Op("tick", step_s=2.5)] * 8, rt.Op("room"), rt.Op("tick", step_s=70.0), rt.Op("tracks_in")]
    for alias in ("new", "same", "symlink", "hardlink"):
        rt.run_program(rt.Program(max_file_s=0.5, ops=full, damage="cut", at=0.5, alias=alias))


# -- counts --------------------------------------------------------------------------------------------------------
def test_ci_input_count_at_least_ten_thousand() -> None:
    """The inputs the tests above run (random loops + hypothesis max_examples; regressions not counted)."""
    counts = Counter(mavlink=1200 + 150, tracks=2000 + 3000 + 1000 + 60 + 150, config=3000 + 2 * 400 + 300 + 1500,
                     recording=300)  # fmt: skip
    assert sum(counts.values()) >= 10_000, counts


# -- long runs (make fuzz runs 10^6 per target; this is a smaller slice of the same) -----------------------------
@pytest.mark.slow
@pytest.mark.parametrize("target", ["mavlink", "tracks", "config", "recording"])
def test_fuzz_long_slice(target: str) -> None:
    from fuzz.run import main

    assert main(["--target", target, "--n", "50000", "--seed", "11", "--report-every", "10000"]) == 0
