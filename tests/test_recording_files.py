"""The recorder's files and live view: rotation by size and age, pruning to the disk budget, the FrameTransform
channel, and the Foxglove WebSocket of `companion run` (recording on or off) and `companion replay`."""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from companion.onboard.recording import Recorder, RecordingConfig

from .conftest import shared_data
from .e2e_util import BIN, free_port, process

# Channels that exist from the start, in run and replay alike (/aid/<source> appear with their first record).
STATIC_CHANNELS = {
    "/mavlink/in": "companion.v1.RawFrame",
    "/tracks/in": "companion.v1.RawFrame",
    "/mavlink/out": "companion.v1.RawFrame",
    "/camera/tracks": "companion.v1.FeatureTracks",
    "/health": "companion.Health",
    "/estimate/location": "foxglove.LocationFix",
    "/estimate/pose_ned": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform",
    "/log": "foxglove.Log",
}


_RNG = np.random.default_rng(3)


def _frame(n: int = 300) -> bytes:
    return _RNG.bytes(n)  # incompressible: the files grow by what is written


def _read_seqs(path: Path) -> list[int]:
    from mcap.reader import make_reader

    from companion.proto import recording_pb2

    with path.open("rb") as f:
        reader = make_reader(f)  # the summary is read: a closed, valid file
        assert reader.get_summary() is not None
        return [
            recording_pb2.RawFrame.FromString(m.data).seq for _, _, m in reader.iter_messages(topics=["/mavlink/in"])
        ]


def test_rotation_by_size_and_pruning_to_budget(tmp_path: Path) -> None:
    """Files rotate at max_file_mb; the oldest are deleted beyond budget_mb; channels survive rotation (the global
    sequence continues across files) and every closed file is a valid MCAP."""
    cfg = RecordingConfig(directory=str(tmp_path), max_file_mb=16 / 1024, max_file_s=1e9, budget_mb=64 / 1024,
                          flush_interval_s=0.0)  # fmt: skip
    rec = Recorder(cfg)
    seen: list[Path] = []
    for _ in range(40):
        for _ in range(20):  # 20 × 300 B per tick: a 16 KiB file rotates every few ticks
            rec.mavlink_in(_frame())
        rec.tick()
        if rec.path not in seen:
            seen.append(rec.path)
    rec.close()
    assert len(seen) >= 8, len(seen)  # rotated by size
    on_disk = sorted(tmp_path.glob("companion-*.mcap"), key=lambda p: seen.index(p))
    assert seen[0] not in on_disk and on_disk[-1] == seen[-1]  # the oldest were pruned, the newest kept
    assert on_disk == seen[len(seen) - len(on_disk) :]  # exactly the oldest ones, in order
    sizes = [p.stat().st_size for p in on_disk]
    # Pruning runs at each rotation (the new file then almost empty): the closed files are within the budget.
    assert sum(sizes[:-1]) <= cfg.budget_mb * 2**20 < sum(sizes[:-1]) + 2 * max(sizes), sizes
    assert all(s >= cfg.max_file_mb * 2**20 for s in sizes[:-1]), sizes  # closed because they reached the size
    seqs = [s for p in on_disk for s in _read_seqs(p)]
    assert seqs == list(range(seqs[0], rec.seq + 1))  # contiguous across files, up to the last frame written


def test_rotation_by_age(tmp_path: Path) -> None:
    """max_file_s = 0: every flush rotates (age is checked at each flush, on the monotonic clock)."""
    rec = Recorder(RecordingConfig(directory=str(tmp_path), max_file_mb=1e6, max_file_s=0.0, flush_interval_s=0.0))
    paths = []
    for _ in range(5):
        rec.mavlink_in(_frame())
        paths.append(rec.path)
        rec.tick()
    rec.close()
    assert len(set(paths)) == 5 and all(p.exists() for p in paths)
    assert [s for p in paths for s in _read_seqs(p)] == [1, 2, 3, 4, 5]


def test_flush_margin_keeps_data_older_than_the_interval(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A tick that comes just under flush_interval_s after the last flush still flushes: a late next tick then
    cannot leave data older than the interval unwritten (what `kill -9` recovery relies on)."""
    import types

    import companion.onboard.recording as recording

    clock = [1000.0]
    fake = types.SimpleNamespace(monotonic=lambda: clock[0], monotonic_ns=time.monotonic_ns, time_ns=time.time_ns,
                                 strftime=time.strftime, gmtime=time.gmtime)  # fmt: skip
    monkeypatch.setattr(recording, "time", fake)
    rec = Recorder(RecordingConfig(directory=str(tmp_path), flush_interval_s=1.0))
    flushes = []

    class Spy:
        def __init__(self, w) -> None:
            self.w = w

        def flush(self) -> None:
            flushes.append(clock[0])
            self.w.flush()

        def close(self) -> None:
            self.w.close()

    rec._writer = Spy(rec._writer)
    for step in (0.5, 0.95, 1.0, 1.95):  # ticks at these times after opening
        clock[0] = 1000.0 + step
        rec.tick()
    rec.close()
    assert flushes == [1000.95, 1001.95]


def test_frame_transform_channel(tmp_path: Path) -> None:
    """The estimate goes out as foxglove.FrameTransform ned → base_link: NED position and the body attitude,
    under the enu → ned transform that Foxglove's 3D panel (an ENU world) starts from."""
    from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3
    from mcap.reader import make_reader

    from companion.nav.rotation import dcm_to_quat, euler_to_dcm

    C = euler_to_dcm(0.1, -0.2, 1.3)
    v3 = np.zeros(3)
    est = type("E", (), {"lat_rad": 0.5, "lon_rad": 2.0, "alt_m": 50.0, "C_b_n": C, "sd_pos_n_m": np.ones(3),
                         "euler_rad": np.array([0.1, -0.2, 1.3]), "sd_euler_rad": v3, "vel_n_mps": v3,
                         "sd_vel_n_mps": v3, "bias_gyro_rps": v3, "sd_bias_gyro_rps": v3, "bias_accel_mps2": v3,
                         "sd_bias_accel_mps2": v3, "reset_counter": 0})()  # fmt: skip
    rec = Recorder(RecordingConfig(directory=str(tmp_path)))
    rec.estimate(12.25, est, np.array([1.0, -2.0, -3.5]))
    rec.close()
    with rec.path.open("rb") as f:
        [(_, _, enu), (schema, _, msg)] = list(make_reader(f).iter_messages(topics=["/tf"]))
    h = 0.5**0.5
    assert enu.data == FrameTransform(timestamp=Timestamp(12, 250_000_000), parent_frame_id="enu",
                                      child_frame_id="ned", translation=Vector3(x=0.0, y=0.0, z=0.0),
                                      rotation=Quaternion(x=h, y=h, z=0.0, w=0.0)).encode()  # fmt: skip
    assert schema.name == "foxglove.FrameTransform" and schema.encoding == "protobuf" and schema.data
    w, x, y, z = dcm_to_quat(C).tolist()
    expected = FrameTransform(
        timestamp=Timestamp(12, 250_000_000),
        parent_frame_id="ned",
        child_frame_id="base_link",
        translation=Vector3(x=1.0, y=-2.0, z=-3.5),
        rotation=Quaternion(x=x, y=y, z=z, w=w),
    )
    assert msg.data == expected.encode()


def test_live_view_without_files(tmp_path: Path) -> None:
    """files = false: no directory, no file, and the live server still advertises every channel."""
    port = free_port(socket.SOCK_STREAM)
    rec = Recorder(RecordingConfig(directory=str(tmp_path / "none"), files=False, foxglove_port=port))
    try:
        assert rec.path is None and rec.server_port == port
        rec.mavlink_in(_frame())
        rec.tick()
        assert set(STATIC_CHANNELS) <= set(_advertised(port, time.monotonic() + 10))
    finally:
        rec.close()
    assert not (tmp_path / "none").exists()


# -- a minimal Foxglove WebSocket client (RFC 6455 handshake and frames; the `websockets` package is not installed)
class _WsClient:
    def __init__(self, port: int, deadline: float) -> None:
        while True:  # until the server listens
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
             f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
             "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode()
        )  # fmt: skip
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self._more()
        head, _, self.buf = self.buf.partition(b"\r\n\r\n")
        lines = head.decode().split("\r\n")
        assert lines[0].split()[1] == "101", lines[0]  # Switching Protocols: the handshake completed
        import hashlib

        accept = base64.b64encode(hashlib.sha1((key + "258EAFA5-E914-47DA-95CA-C5AB0DC85B11").encode()).digest())
        headers = {k.strip().lower(): v.strip() for k, _, v in (x.partition(":") for x in lines[1:])}
        assert headers["sec-websocket-accept"] == accept.decode()

    def _more(self) -> None:
        chunk = self.sock.recv(65536)
        if not chunk:
            raise ConnectionError("server closed the connection")
        self.buf += chunk

    def recv(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next frame from the server (unmasked, unfragmented as Foxglove sends them)."""
        while len(self.buf) < 2:
            self._more()
        n, off = self.buf[1] & 0x7F, 2
        if n in (126, 127):
            off = 4 if n == 126 else 10
            while len(self.buf) < off:
                self._more()
            n = struct.unpack(">H" if off == 4 else ">Q", self.buf[2:off])[0]
        while len(self.buf) < off + n:
            self._more()
        op, payload, self.buf = self.buf[0] & 0x0F, self.buf[off : off + n], self.buf[off + n :]
        return op, payload

    def send_json(self, obj: dict) -> None:
        data, mask = json.dumps(obj).encode(), os.urandom(4)
        assert len(data) < 126
        self.sock.sendall(bytes([0x81, 0x80 | len(data)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def close(self) -> None:
        self.sock.close()


def _advertised(port: int, deadline: float, subscribe: str | None = None) -> dict[str, str]:
    """Topic → schema name of every channel the server advertises; with ``subscribe``, also waits for one message
    on that topic (a binary MessageData frame, opcode 1 in its first byte)."""
    ws = _WsClient(port, deadline)
    try:
        channels: dict[str, dict] = {}
        info = None
        while info is None or not channels:
            op, payload = ws.recv()
            if op == 1:
                m = json.loads(payload)
                if m["op"] == "serverInfo":
                    info = m
                elif m["op"] == "advertise":
                    channels |= {c["topic"]: c for c in m["channels"]}
        assert info["name"] == "companion"
        if subscribe is not None:
            cid = channels[subscribe]["id"]
            ws.send_json({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": cid}]})
            while True:
                op, payload = ws.recv()
                if op == 2 and payload[0] == 1:
                    assert struct.unpack("<I", payload[1:5])[0] == 7  # our subscription id
                    break
        return {t: c["schemaName"] for t, c in channels.items()}
    finally:
        ws.close()


@pytest.mark.live
@pytest.mark.parametrize("record", [False, True], ids=["no_record", "recording"])
def test_run_foxglove(tmp_path: Path, record: bool) -> None:
    """`companion run --foxglove PORT`, recording or not (--no-record): the channels are served live and data flows
    (an autopilot's heartbeats on /mavlink/in); without recording nothing is written."""
    import threading

    from companion.adapters.mavlink_io import mavutil

    port, udp = free_port(socket.SOCK_STREAM), free_port()
    cmd = [str(BIN / "companion"), "run", "--link", f"udpin:127.0.0.1:{udp}", "--no-zenoh", "--record-dir",
           str(tmp_path / "rec"), "--foxglove", str(port), *([] if record else ["--no-record"])]  # fmt: skip
    done = threading.Event()

    def autopilot() -> None:
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udp}", source_system=1, source_component=1)
        while not done.wait(0.2):
            conn.mav.heartbeat_send(1, 3, 0, 0, 4)
        conn.close()

    with process(cmd, tmp_path / "comp.log"):
        hb = threading.Thread(target=autopilot, daemon=True)
        hb.start()
        try:
            got = _advertised(port, time.monotonic() + 30, subscribe="/mavlink/in")
        finally:
            done.set()
            hb.join()
    assert {t: got.get(t) for t in STATIC_CHANNELS} == STATIC_CHANNELS
    assert len(list((tmp_path / "rec").glob("*.mcap"))) == 1 if record else not (tmp_path / "rec").exists()


@pytest.mark.live
def test_replay_foxglove(tmp_path: Path) -> None:
    """`companion replay LOG --foxglove PORT` serves the same channels, paced to real time by default, and the log's
    frames flow on /mavlink/in. SIGINT stops it even when it was started with SIGINT ignored (inherited from a
    background job or a test runner's worker: Python then installs no handler of its own; it hung before)."""
    path = shared_data("mavlink", "sitl_vtol.tlog")
    port = free_port(socket.SOCK_STREAM)
    p = subprocess.Popen([str(BIN / "companion"), "replay", str(path), "--quiet", "--allow-slow-imu", "--foxglove",
                          str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))  # fmt: skip
    try:
        got = _advertised(port, time.monotonic() + 30, subscribe="/mavlink/in")
        assert p.poll() is None  # still replaying: 209 s of log at real time
    finally:
        p.send_signal(signal.SIGINT)
        try:
            _, err = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            raise
    assert p.returncode == 0
    assert {t: got.get(t) for t in STATIC_CHANNELS} == STATIC_CHANNELS
    assert f"live Foxglove view on ws://127.0.0.1:{port}, replaying at 1× real time" in err


def test_foxglove_port_in_use_is_one_line(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        for cmd in (["replay", str(tmp_path / "x.tlog")], ["run", "--no-zenoh", "--no-record"]):
            r = subprocess.run([str(BIN / "companion"), *cmd, "--foxglove", str(port)], capture_output=True,
                               text=True, timeout=60)  # fmt: skip
            assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
            assert f"--foxglove {port}" in r.stderr and "in use" in r.stderr
