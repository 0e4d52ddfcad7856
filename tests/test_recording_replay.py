"""Recording, crash recovery and replay: replay of a live recording is that run, byte for byte."""

from __future__ import annotations

import csv
import os
import signal
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from companion.adapters.mavlink_io import mavlink, mavutil
from companion.onboard.config import load_config
from companion.onboard.recording_channels import recorded_outputs
from companion.record.recover import recover
from companion.record.replay import Rate, Replayer, ReplayError, summary_lines, write_csv

from .conftest import shared_data
from .e2e_util import BIN, free_port, process, wait_for_line


def _attitudes_from_recording(path: Path) -> list[tuple]:
    return list(recorded_outputs(path))  # every ATTITUDE and VISION_POSITION_ESTIMATE sent, as (type, fields)


@pytest.fixture(scope="module")
def live_recording(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("live")
    port = free_port()
    comp = [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{port}", "--no-zenoh",
            "--record-dir", str(tmp / "rec")]  # fmt: skip
    sim = [str(BIN / "companion-sitl"), "--link", f"udpout:127.0.0.1:{port}", "--speedup", "8", "--duration", "25",
           "--seed", "5", "--fault", "garbage:12:0.5", "--fault", "duplicate:14:0.5"]  # fmt: skip
    with process(comp, tmp / "comp.log"):
        time.sleep(1.2)
        assert subprocess.run(sim, capture_output=True, timeout=120).returncode == 0
        time.sleep(0.5)
    files = list((tmp / "rec").glob("*.mcap"))
    assert len(files) == 1
    return files[0]


@pytest.mark.live
def test_replay_of_live_recording_is_identical(live_recording: Path, tmp_path: Path) -> None:
    live = _attitudes_from_recording(live_recording)
    assert len(live) > 500
    out = tmp_path / "replay.mcap"
    r = Replayer(load_config(None), progress=False, out_mcap=out)
    res = r.run(live_recording)
    replay = _attitudes_from_recording(out)
    assert replay == live  # every ATTITUDE and VISION_POSITION_ESTIMATE, every field, bit for bit
    assert res.service.counters["mavlink.bad_data"] > 0  # the injected garbage is in the recording too
    write_csv(tmp_path / "e.csv", res)
    header = (tmp_path / "e.csv").read_text().splitlines()[0]
    assert header.startswith(
        "time_s,lat_deg,lon_deg,alt_m,vn_mps,ve_mps,vd_mps,roll_deg,pitch_deg,yaw_deg,sd_roll_deg,sd_pitch_deg,sd_yaw_deg"
    )


@pytest.mark.live
def test_cut_recording_replays_its_readable_part(live_recording: Path, tmp_path: Path) -> None:
    """A recording cut in the middle (a killed writer leaves no footer, perhaps half a chunk): replay reads it up to
    the last complete chunk, reproduces the live outputs up to there, and says where it is cut (exit status 3)."""
    data = live_recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "replay.mcap"
    res = Replayer(load_config(None), progress=False, out_mcap=out).run(cut)
    assert res.truncated.startswith("truncated at byte ") and f" of {len(data) // 2:,}: no footer" in res.truncated
    live, replay = _attitudes_from_recording(live_recording), _attitudes_from_recording(out)
    assert 100 < len(replay) < len(live) and replay == live[: len(replay)]
    r = subprocess.run([str(BIN / "companion"), "replay", str(cut), "--quiet"], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 3 and r.stderr.strip().splitlines()[-1].startswith(f"companion: error: {cut}: truncated")


@pytest.mark.live
def test_replay_cli_on_recording(live_recording: Path, tmp_path: Path) -> None:
    r = subprocess.run(
        [str(BIN / "companion"), "replay", str(live_recording), "--quiet", "--csv", str(tmp_path / "o.csv")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "gps_pos: fused" in r.stdout and (tmp_path / "o.csv").exists()


@pytest.mark.live
@pytest.mark.parametrize("mode", ["pair", "window"])
def test_replay_of_live_recording_with_vision_is_identical(tmp_path: Path, mode: str) -> None:
    """Determinism with vision: a live run with ideal feature tracks over Zenoh (companion-sitl --camera tracks,
    25 simulated seconds at 4×) replays to the very same ATTITUDE and VISION_POSITION_ESTIMATE, vision fused; in
    the single-pair mode (the service's default) and with the sliding window of clones (``filter.vision.mode =
    "window"`` from the service's configuration file, which the recording carries and the replay uses)."""
    import socket

    mport, zport, sport = free_port(), free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    cfg = tmp_path / "companion.toml"
    cfg.write_text(f'[filter.vision]\nmode = "{mode}"\n')
    comp = [str(BIN / "companion"), "run", "--config", str(cfg), "--link", f"udpin:127.0.0.1:{mport}",
            "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--record-dir", str(tmp_path / "rec"),
            "--health-file", str(tmp_path / "health.json")]  # fmt: skip
    sim = [str(BIN / "companion-sitl"), "--scenario", "paper", "--link", f"udpout:127.0.0.1:{mport}", "--speedup",
           "4", "--duration", "25", "--seed", "2", "--camera", "tracks", "--zenoh-connect", f"tcp/127.0.0.1:{zport}",
           "--zenoh-listen", f"tcp/127.0.0.1:{sport}"]  # fmt: skip
    with process(comp, tmp_path / "comp.log") as proc:
        # The service's own word that its Zenoh endpoint is up: a simulator started before it sends its first
        # tracks into nothing, and on a loaded machine the service's start-up takes seconds.
        wait_for_line(tmp_path / "comp.log", "; tracks on ", proc)
        r = subprocess.run(sim, capture_output=True, timeout=120)
        assert r.returncode == 0, r.stdout[-2000:]
        time.sleep(0.5)
    [rec] = (tmp_path / "rec").glob("*.mcap")
    live = _attitudes_from_recording(rec)
    out = tmp_path / "replay.mcap"
    res = Replayer(load_config(None), progress=False, out_mcap=out).run(rec)
    nav = res.service.nav
    assert nav.cfg.vision.mode == mode  # the recorded configuration, not the default given to the Replayer
    c = nav.counters
    assert res.links["tracks"] > 150 and c["vision.fused"] > 5, (res.links, dict(c))
    if mode == "window":
        # The window pairs every other frame (the single pair about one frame in eight here), and clones the rest.
        assert c["vision.fused"] > 40 and c["vision.keyframe"] > 40, dict(c)
    assert sum(t == "VISION_POSITION_ESTIMATE" for t, _ in live) > 300
    print(f"\nvision replay ({mode}): {len(live)} outputs, {res.links['tracks']} track messages, "
          f"{c['vision.fused']} vision updates fused")  # fmt: skip
    assert _attitudes_from_recording(out) == live  # every field, bit for bit, vision updates included


@pytest.mark.live
def test_kill_9_then_recover(tmp_path: Path) -> None:
    """SIGKILL while recording: at least 99% of the messages older than 1 s are recovered."""
    port = free_port()
    rec_dir = tmp_path / "rec"
    p = subprocess.Popen(
        [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{port}", "--no-zenoh",
         "--record-dir", str(rec_dir)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:  # until the service is up: it answers a heartbeat with requests
            conn.mav.heartbeat_send(1, 3, 0, 0, 4)
            if conn.recv_match(blocking=True, timeout=0.3) is not None:
                break
        sent: list[float] = []
        for k in range(600):  # 6 s at 100 Hz
            conn.mav.raw_imu_send(k * 10_000, 0, 0, -1000, 0, 0, 0, 0, 0, 0)
            sent.append(time.monotonic())
            time.sleep(0.01)
        kill_at = time.monotonic()
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=5)
    finally:
        if p.poll() is None:
            p.kill()
    src = next(rec_dir.glob("*.mcap"))
    n, why = recover(src, tmp_path / "ok.mcap")
    parser = mavlink.MAVLink(None)
    imu = []  # (sample index, host receive time) of every recovered RAW_IMU
    for recv_ns, data in _raw_frames(tmp_path / "ok.mcap"):
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "RAW_IMU":
                imu.append((m.time_usec // 10_000, recv_ns * 1e-9))
    ks = [k for k, _ in imu]
    # The recovered samples are a gap-free prefix of what was sent (sample k carries k in its time_usec) ...
    assert ks == list(range(len(ks))), (n, why)
    # ... and of the messages older than 1 s at the kill (sent before kill − 1 s), at least 99% are in it. Counted
    # from the sender's clock, so a service that lagged behind its socket would fail this too.
    old = [k for k, t in enumerate(sent) if t < kill_at - 1.0]
    assert len(old) > 300  # the recording ran for most of the 6 s
    present = set(ks)
    saved = sum(k in present for k in old)
    newest = f"newest recovered {imu[-1][1] - kill_at:+.2f} s"
    print(f"\nkill -9: {saved} of the {len(old)} samples older than 1 s recovered; {newest}")
    assert saved >= 0.99 * len(old), (saved, len(old), newest, n, why)
    # The damaged file itself replays up to its cut (here refused for want of GPS), saying where it is cut.
    with pytest.raises(ReplayError, match=f"no GPS_RAW_INT.*truncated at byte .* the {n:,} messages before it"):
        Replayer(load_config(None), progress=False).run(src)


def _raw_frames(path: Path) -> list[tuple[int, bytes]]:
    from mcap.reader import make_reader

    from companion.proto import recording_pb2

    out = []
    with path.open("rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/mavlink/in"], log_time_order=False):
            r = recording_pb2.RawFrame.FromString(m.data)
            if r.link == "mavlink":
                out.append((r.recv_mono_ns, r.data))
    return out


def test_slow_imu_tlog_refused_or_labelled() -> None:
    """sitl_vtol.tlog: RAW_IMU at 3.8 Hz over the whole log (its first 40 samples, with start-up pauses, span
    20.6 s: the former 40-sample estimate said 1.9 Hz)."""
    path = shared_data("mavlink", "sitl_vtol.tlog")
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--quiet"], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "IMU (RAW_IMU) at 3.8 Hz (795 samples over 209.4 s), below the 40 Hz the filter needs; refused" in r.stderr
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--quiet", "--allow-slow-imu"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0 and "DEGRADED: IMU at 3.8 Hz" in r.stdout
    assert "IMU 795 samples (3.8 Hz), GPS 799 messages (3.8 Hz; 799 fixes to the filter)" in r.stdout


def test_rate_over_the_whole_log() -> None:
    """Intervals over their total length: repeated stamps, a reboot (backwards) and a clock jump are no intervals;
    a pause is one."""
    r = Rate()
    for t in (10.0, 10.25, 10.25, 10.5, 15.5, 0.1, 0.35, 1000.35):
        r.add(t)
    assert (r.n, r.intervals) == (8, 4) and r.span_s == pytest.approx(5.75) and r.hz == pytest.approx(4 / 5.75)
    assert Rate().hz != Rate().hz  # NaN: no rate without an interval


def test_no_imu_lists_what_was_found(tmp_path: Path) -> None:
    path = shared_data("mavlink", "sitl_vtol.tlog")
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--quiet", "--imu-message", "HIGHRES_IMU"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "no HIGHRES_IMU messages; IMU-like ones found: SCALED_IMU2 796, RAW_IMU 795; other messages: " in r.stderr
    assert "PARAM_VALUE 1,147, SIMSTATE 889, AHRS2 889" in r.stderr and "--imu-message NAME" in r.stderr
    cfg = tmp_path / "c.toml"
    cfg.write_text("[imu]\ninstance = 1\n")
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--quiet", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2 and "no RAW_IMU messages of instance 1 (RAW_IMU of other instances: id 0: 795)" in r.stderr


@pytest.mark.parametrize("content", [b"", b"\x89MCAP0\r\nthis is not mcap", b"\x00\x01garbage"])
def test_bad_logs_one_line(tmp_path: Path, content: bytes) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    r = subprocess.run([str(BIN / "companion"), "replay", str(p), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_real_arducopter_log_replays_against_its_own_attitude(tmp_path: Path) -> None:
    """The real 49 Hz ArduCopter flight: completes, CSV and plots written, attitude close to ArduPilot's ATT
    after convergence (to 238 s: the log ends in a crash at 239 s)."""
    from companion.record.replay import reference_difference

    path = shared_data("mavlink", "arducopter_real_log171.bin")
    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "arducopter_log.toml")
    res = Replayer(cfg, progress=False).run(path)
    d = reference_difference(res, "autopilot ATT", 45.0, 238.0)
    assert d is not None and d["n"] > 1000
    assert d["roll_rms_deg"] < 3.0 and d["pitch_rms_deg"] < 3.0 and d["yaw_rms_deg"] < 5.0, d
    from companion.analysis.replay_plots import plot_all

    files = plot_all(res, tmp_path / "plots", 45.0)
    assert {f.name for f in files} >= {"state.png", "position.png", "innovations.png", "reference_difference.png"}


def test_dataflash_reference_is_rotated_back_by_ahrs_trim() -> None:
    """ArduPilot's ATT and AHR2 are euler − AHRS_TRIM (the vehicle body, not the IMU frame the filter estimates;
    this log's trim is 1.18° roll, 0.30° pitch): the replay's reference adds the logged trim back."""
    from pymavlink.DFReader import DFReader_binary

    path = shared_data("mavlink", "arducopter_real_log171.bin")
    log = DFReader_binary(str(path))
    first = log.recv_match(type="ATT")
    log.rewind()
    trim = {m.Name: m.Value for m in iter(lambda: log.recv_match(type="PARM"), None) if m.Name.startswith("AHRS_TRIM")}
    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "arducopter_log.toml")
    res = Replayer(cfg, progress=False).run(path)
    _, roll, pitch, yaw = res.reference["autopilot ATT"][0]
    assert roll == pytest.approx(np.radians(first.Roll) + trim["AHRS_TRIM_X"], abs=1e-9)
    assert pitch == pytest.approx(np.radians(first.Pitch) + trim["AHRS_TRIM_Y"], abs=1e-9)
    assert yaw == pytest.approx(np.radians(first.Yaw), abs=1e-9)
    assert res.reference_trim_rad == pytest.approx((trim["AHRS_TRIM_X"], trim["AHRS_TRIM_Y"]))


@pytest.fixture(scope="module")
def sim_tlog(tmp_path_factory) -> tuple[Path, Path, object]:
    """A 40 s simulated flight as a tlog (RAW_IMU 100 Hz, GPS_RAW_INT 1 Hz) and its feature tracks (10 Hz) in an
    MCAP recording: (tlog, tracks file, the simulation)."""
    from companion.adapters.tracks_codec import encode_tracks
    from companion.onboard.recording import Recorder, RecordingConfig
    from sitl.mavlink_io import gps_raw_int, heartbeat, imu_message
    from sitl.scenarios import make_scenario, simulate

    tmp = tmp_path_factory.mktemp("simtlog")
    sc = make_scenario("paper", duration_s=40.0)
    sim = simulate(sc, 7, camera=True)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tlog = tmp / "f.tlog"
    rec = Recorder(RecordingConfig(directory=str(tmp / "tr")))
    with tlog.open("wb") as f:
        f.write(struct.pack(">Q", 0) + heartbeat(enc).pack(enc))
        for t, kind, x in sim.events():
            t_us = round(t * 1e6)
            if kind == sim.FRAME:
                rec.tracks_in(encode_tracks(t_us, x.ids, x.uv, 2.0, sc.camera.fx_px, sc.camera.fx_px, x.seq))
                continue
            if kind == sim.IMU:
                m = imu_message(enc, "raw", t_us, x.dvel_b_mps / x.dt_s, x.dtheta_b_rad / x.dt_s)
            else:
                m = gps_raw_int(enc, t_us, x)
            f.write(struct.pack(">Q", t_us) + m.pack(enc))
    rec.close()
    return tlog, rec.path, sim


@pytest.fixture(scope="module")
def sim_replay(sim_tlog):
    tlog, tracks, _ = sim_tlog
    # The paper scenario's IMU through RAW_IMU: the filter assumes what the simulator flies
    return Replayer(load_config(None, "paper-raw-imu"), progress=False).run(tlog, tracks)


def test_tlog_with_tracks_from_mcap(sim_tlog, sim_replay) -> None:
    """`--tracks FILE`: a tlog (MAVLink only) plus feature tracks from an MCAP, merged by frame time; the summary
    gives every input's count and rate."""
    tlog, _, sim = sim_tlog
    res = sim_replay
    nav = res.service.nav
    assert nav.counters["vision.fused"] > 20 and res.service.counters["tracks.received"] > 300
    truth_yaw = [sim.truth.state([t]).euler_rad[0, 2] for t, _ in res.estimates[-50:]]
    est_yaw = [e.euler_rad[2] for _, e in res.estimates[-50:]]
    assert np.degrees(np.max(np.abs(np.array(est_yaw) - np.array(truth_yaw)))) < 1.0
    assert res.truncated is None
    n_imu, n_gps, n_frames = len(sim.imu), len(sim.gps), len(sim.frames)
    line = summary_lines(res, tlog)[1]
    assert line.startswith(f"  IMU {n_imu} samples (100.0 Hz), GPS {n_gps} messages (1.0 Hz; {n_gps} fixes to the "
                           f"filter), tracks {n_frames} frames (10.0 Hz mean), "), line  # fmt: skip


def test_bias_sigma_in_estimate_csv_and_plot(sim_replay, tmp_path: Path) -> None:
    """Bias σ: the covariance diagonal in the estimate, after the CSV columns of docs/design.md §5, ±3σ on plots."""
    from companion.analysis.replay_plots import state_figure

    res = sim_replay
    nav = res.service.nav
    e = nav.estimate()
    d = np.sqrt(np.diag(nav.filter.P))
    assert np.array_equal(e.sd_bias_gyro_rps, d[9:12]) and np.array_equal(e.sd_bias_accel_mps2, d[12:15])
    first, last = res.estimates[0][1], res.estimates[-1][1]
    assert np.all(last.sd_bias_accel_mps2 < first.sd_bias_accel_mps2)  # observed while flying: σ falls
    write_csv(tmp_path / "e.csv", res)
    rows = list(csv.reader((tmp_path / "e.csv").open()))
    design = ["time_s", "lat_deg", "lon_deg", "alt_m", "vn_mps", "ve_mps", "vd_mps", "roll_deg", "pitch_deg",
              "yaw_deg", "sd_roll_deg", "sd_pitch_deg", "sd_yaw_deg"]  # fmt: skip
    assert rows[0][:13] == design  # docs/design.md §5, first and exactly
    assert rows[0][-6:] == ["sd_bgx_rps", "sd_bgy_rps", "sd_bgz_rps", "sd_bax_mps2", "sd_bay_mps2", "sd_baz_mps2"]
    assert len(rows) == len(res.estimates) + 1 and all(len(r) == len(rows[0]) for r in rows)
    got = np.array(rows[-1][-6:], dtype=float)
    want = np.concatenate([last.sd_bias_gyro_rps, last.sd_bias_accel_mps2])
    np.testing.assert_allclose(got, want, rtol=1e-3)
    t = np.array([x for x, _ in res.estimates])
    E = [x for _, x in res.estimates]
    fig, axes = state_figure(t, E)
    bias = {2: np.degrees([x.bias_gyro_rps for x in E]), 3: np.array([x.bias_accel_mps2 for x in E])}
    sd = {2: np.degrees([x.sd_bias_gyro_rps for x in E]), 3: np.array([x.sd_bias_accel_mps2 for x in E])}
    for row in range(4):
        for k in range(3):
            bands = axes[row, k].collections
            assert len(bands) == 1, (row, k)  # every panel has its ±3σ band
            if row in bias:
                y = bands[0].get_paths()[0].vertices[:, 1]
                assert y.max() == pytest.approx((bias[row][:, k] + 3 * sd[row][:, k]).max(), rel=1e-9)
                assert y.min() == pytest.approx((bias[row][:, k] - 3 * sd[row][:, k]).min(), rel=1e-9)
    import matplotlib.pyplot as plt

    plt.close(fig)


def _record_ends(data: bytes) -> list[int]:
    from companion.record.replay_logs import ReplayResult, tlog_messages

    return [end for end, _ in tlog_messages(data, ReplayResult("tlog"))]


def test_truncated_tlog_replays_to_the_cut_and_says_where(sim_tlog, tmp_path: Path) -> None:
    """A tlog cut mid-record (power cut): the records before the cut are replayed, outputs are written, and one
    last line gives the byte of the cut, what is left of the record and how much was read; exit status 3."""
    tlog, _, _ = sim_tlog
    full = tlog.read_bytes()
    ends = _record_ends(full)
    assert ends[-1] == len(full)
    good, last = ends[-2], ends[-1] - ends[-2]
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(full[: len(full) - 5])
    r = subprocess.run([str(BIN / "companion"), "replay", str(cut), "--quiet", "--csv", str(tmp_path / "c.csv")],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 3, r.stderr
    assert r.stderr.strip().splitlines()[-1] == (
        f"companion: error: {cut}: truncated at byte {good:,} of {len(full) - 5:,}: its last record is cut off "
        f"({last - 5} of its {last} bytes); the {len(ends) - 1:,} messages before it were replayed"
    )
    assert "final σ" in r.stdout and (tmp_path / "c.csv").stat().st_size > 0  # the readable part was replayed
    cfg = load_config(None)
    cut.write_bytes(full[: good + 3])  # cut inside the next record's timestamp
    res = Replayer(cfg, progress=False).run(cut)
    assert res.truncated == (
        f"truncated at byte {good:,} of {good + 3:,}: its last record is cut off in its timestamp (3 of 8 bytes); "
        f"the {len(ends) - 1:,} messages before it were replayed"
    )
    cut.write_bytes(full[:good])  # cut exactly between records: nothing to see
    assert Replayer(cfg, progress=False).run(cut).truncated is None


def test_truncated_dataflash_replays_to_the_cut_and_says_where(tmp_path: Path) -> None:
    """The real ArduCopter log cut mid-record at 2,000,001 bytes: 162 s of it replay; the cut is named."""
    path = shared_data("mavlink", "arducopter_real_log171.bin")
    cut = tmp_path / "cut.bin"
    with path.open("rb") as f:
        cut.write_bytes(f.read(2_000_001))
    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "arducopter_log.toml")
    res = Replayer(cfg, progress=False).run(cut)
    assert res.truncated is not None and res.truncated.startswith(
        "truncated at byte 1,999,986 of 2,000,001: its last record (IMU, 43 bytes) has only 15 of them; the "
    ), res.truncated
    assert res.imu.n > 7900 and len(res.estimates) > 2000


def test_paced_replay_follows_sensor_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """--speed X: items are released at X × the log's sensor time (on a fake clock); a long gap is not waited."""
    import types

    import companion.record.replay as replay

    now, slept = [0.0], []

    def sleep(d: float) -> None:
        slept.append(d)
        now[0] += d

    monkeypatch.setattr(replay, "time", types.SimpleNamespace(monotonic=lambda: now[0], sleep=sleep))
    times = [k * 0.01 for k in range(501)] + [65.0 + k * 0.01 for k in range(101)]  # 5 s, a 60 s gap, 1 s
    clock = Rate()
    for t in replay._pace(times, clock, 4.0):
        clock.add(t)
    # Each item waits for the stamp before it: 5 s up to the gap, then 0.99 s, at 4×; the gap re-anchors.
    assert sum(slept) == pytest.approx((5.0 + 0.99) / 4.0, abs=1e-9)
    assert max(slept) < 0.01



def test_host_time_decisions_replay_on_the_recorded_receive_times(tmp_path: Path) -> None:
    """Which autopilot the service follows depends on host time (another system's HEARTBEAT is taken only after
    ours has been silent 5 s). The receive time that decision used is recorded with the frame, and the replay
    passes it back: system 2 takes over after 6 s of silence of system 1, live and replayed, although the replay
    runs in milliseconds (on the replay's own clock system 2 would be refused)."""
    from companion.onboard.recording import TOPIC_MAVLINK_IN, Recorder, RecordingConfig
    from companion.onboard.service import CompanionService
    from companion.record.replay_logs import ReplayResult, raw_frames, read_mcap

    def link():  # somewhere to send the stream requests: the discard port on loopback
        return mavutil.mavlink_connection("udpout:127.0.0.1:9", source_system=1)

    rec = Recorder(RecordingConfig(directory=str(tmp_path / "rec"), flush_interval_s=0.0))
    svc = CompanionService(load_config(None), link(), rec)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    parser = mavlink.MAVLink(None)
    for system, times in ((1, (0.0, 1.0, 2.0)), (2, (3.0, 8.0, 9.0))):
        enc = mavlink.MAVLink(None, srcSystem=system, srcComponent=1)
        for t in times:
            (msg,) = parser.parse_buffer(hb.pack(enc))
            svc.handle(msg, now_s=1000.0 + t)
    assert svc.target_system == 2 and svc.counters["rx.other_autopilot"] == 1  # refused at 3 s, taken at 8 s
    rec.close()
    (path,) = (tmp_path / "rec").glob("*.mcap")
    # The replayer's MAVLink loop, without its IMU checks (a recording of heartbeats alone is refused as a log).
    again = CompanionService(load_config(None), link(), None, replay=True)
    records = raw_frames(read_mcap(path, (TOPIC_MAVLINK_IN,)).messages, ReplayResult("mcap"))
    for r in sorted(records, key=lambda r: r.seq):
        for msg in parser.parse_buffer(r.data) or []:
            again.handle(msg, r.recv_mono_ns * 1e-9)
    assert again.target_system == 2 and again.counters["rx.other_autopilot"] == 1
