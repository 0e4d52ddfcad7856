"""Recording, crash recovery and replay: replay of a live recording is that run, byte for byte."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from companion.adapters.mavlink_io import mavlink, mavutil
from companion.config import load_config
from companion.recover import recover
from companion.replay import Replayer, ReplayError, write_csv

from .conftest import shared_data
from .e2e_util import BIN, free_port, process


def _attitudes_from_recording(path: Path, topic: str = "/mavlink/out") -> list[tuple]:
    from mcap.reader import make_reader

    from companion.proto import recording_pb2

    parser = mavlink.MAVLink(None)
    out = []
    with path.open("rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False):
            for msg in parser.parse_buffer(recording_pb2.RawFrame.FromString(m.data).data) or []:
                if msg.get_type() in ("ATTITUDE", "VISION_POSITION_ESTIMATE"):
                    d = msg.to_dict()
                    d.pop("mavpackettype")
                    out.append((msg.get_type(), tuple(v if not isinstance(v, list) else tuple(v) for v in d.values())))
    return out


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


def test_replay_cli_on_recording(live_recording: Path, tmp_path: Path) -> None:
    r = subprocess.run(
        [str(BIN / "companion"), "replay", str(live_recording), "--quiet", "--csv", str(tmp_path / "o.csv")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "gps_pos: fused" in r.stdout and (tmp_path / "o.csv").exists()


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
    # Nothing the service had received more than a flush interval (1 s) before the kill is missing: the
    # recovered samples are a gap-free prefix of what was sent, and the newest is younger than kill − 1 s plus
    # a margin for the loop's tick and a loaded machine's scheduling (a run under CI load measured 1.03 s).
    assert ks == list(range(len(ks))), (n, why)
    assert imu[-1][1] >= kill_at - 1.5, (imu[-1][1] - kill_at, n, why)
    assert len(ks) >= 0.5 * len(sent)  # and the recording did run for most of the 6 s
    with pytest.raises(ReplayError):
        Replayer(load_config(None), progress=False).run(src)  # the damaged file itself is refused, clearly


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
    path = shared_data("mavlink", "sitl_vtol.tlog")
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and "below the 40 Hz" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--quiet", "--allow-slow-imu"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0 and "DEGRADED" in r.stdout


@pytest.mark.parametrize("content", [b"", b"\x89MCAP0\r\nthis is not mcap", b"\x00\x01garbage"])
def test_bad_logs_one_line(tmp_path: Path, content: bytes) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    r = subprocess.run([str(BIN / "companion"), "replay", str(p), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_real_arducopter_log_replays_against_its_own_attitude(tmp_path: Path) -> None:
    """The real 49 Hz ArduCopter flight: completes, CSV and plots written, attitude close to ArduPilot's ATT
    after convergence (to 238 s: the log ends in a crash at 239 s)."""
    from companion.replay import reference_difference

    path = shared_data("mavlink", "arducopter_real_log171.bin")
    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "arducopter_log.toml")
    res = Replayer(cfg, progress=False).run(path)
    d = reference_difference(res, "autopilot ATT", 45.0, 238.0)
    assert d is not None and d["n"] > 1000
    assert d["roll_rms_deg"] < 3.0 and d["pitch_rms_deg"] < 3.0 and d["yaw_rms_deg"] < 5.0, d
    from companion.replay_plots import plot_all

    files = plot_all(res, tmp_path / "plots", 45.0)
    assert {f.name for f in files} >= {"state.png", "position.png", "innovations.png", "reference_difference.png"}


def test_tlog_with_tracks_from_mcap(tmp_path: Path) -> None:
    """`--tracks FILE`: a tlog (MAVLink only) plus feature tracks from an MCAP, merged by frame time."""
    import struct

    from companion.adapters.tracks_codec import encode_tracks
    from companion.recording import Recorder, RecordingConfig
    from sitl.mavlink_io import gps_raw_int, heartbeat, imu_message
    from sitl.scenarios import make_scenario, simulate

    sc = make_scenario("paper", duration_s=40.0)
    sim = simulate(sc, 7, camera=True)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tlog = tmp_path / "f.tlog"
    rec = Recorder(RecordingConfig(directory=str(tmp_path / "tr")))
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
    res = Replayer(load_config(None), progress=False).run(tlog, rec.path)
    nav = res.service.nav
    assert nav.counters["vision.fused"] > 20 and res.service.counters["tracks.received"] > 300
    truth_yaw = [sim.truth.state([t]).euler_rad[0, 2] for t, _ in res.estimates[-50:]]
    est_yaw = [e.euler_rad[2] for _, e in res.estimates[-50:]]
    import numpy as np

    assert np.degrees(np.max(np.abs(np.array(est_yaw) - np.array(truth_yaw)))) < 1.0
