"""systemd integration: the units verify clean, `companion install-systemd`, sd_notify against a fake NOTIFY_SOCKET
(READY only after the autopilot is heard; WATCHDOG=1 while each daemon's loop runs, IMU or camera frames or not;
STATUS says why),
the configuration keys systemd relies on, and journald-friendly logging."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from companion.adapters.mavlink_io import mavlink, mavutil
from companion.adapters.sdnotify import SdNotify, SystemdReporter
from companion.onboard.config import ConfigError, load_config, resolve_directories
from companion.onboard.install_systemd import render_unit
from companion.onboard.logsetup import JournalFormatter, priority, setup_logging, under_systemd

from .e2e_util import BIN, free_port, process, wait_until

ROOT = Path(__file__).resolve().parents[1]
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
UNITS = ("companion.service", "companion-camera.service")
WATCHDOG_USEC = 1_000_000  # the daemons ping every 0.5 s


# -- a fake service manager ---------------------------------------------------------------------------------------
class NotifySocket:
    """What systemd listens on: an AF_UNIX datagram socket (a file, or ``abstract`` namespace), read by a thread.
    ``messages`` holds (host monotonic time of arrival, datagram text)."""

    def __init__(self, abstract: bool = False) -> None:
        self._dir = tempfile.mkdtemp(prefix="sdn", dir="/tmp")  # sun_path has 108 bytes: tmp_path can be longer
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if abstract:
            name = f"companion-test-{os.getpid()}-{id(self)}"
            self.sock.bind("\0" + name)
            self.address = "@" + name
        else:
            self.address = os.path.join(self._dir, "notify")
            self.sock.bind(self.address)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data.decode()))

    def snapshot(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self.messages)

    def with_field(self, field: str, since: float = -math.inf) -> list[tuple[float, str]]:
        """Messages after ``since`` carrying ``field`` (e.g. "READY=1", "WATCHDOG=1", "STATUS=")."""
        return [(t, m) for t, m in self.snapshot() if t > since and any(f.startswith(field) for f in m.split("\n"))]

    def wait_for(self, field: str, since: float = -math.inf, contains: str = "", timeout: float = 10.0) -> float:
        """Arrival time of the first message after ``since`` with ``field`` (and ``contains``); fails on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            for t, m in self.with_field(field, since):
                if contains in m:
                    return t
            if time.monotonic() > deadline:
                raise AssertionError(f"no {field!r} containing {contains!r} within {timeout} s: {self.snapshot()}")
            time.sleep(0.01)

    def statuses(self, since: float = -math.inf) -> list[str]:
        return [f[7:] for _, m in self.with_field("STATUS=", since) for f in m.split("\n") if f.startswith("STATUS=")]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        self.sock.close()
        shutil.rmtree(self._dir, ignore_errors=True)


@pytest.fixture
def notify_socket() -> Iterator[NotifySocket]:
    ns = NotifySocket()
    try:
        yield ns
    finally:
        ns.close()


def daemon_env(ns: NotifySocket, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("JOURNAL_STREAM", "INVOCATION_ID", "WATCHDOG_PID")}
    env.update(NOTIFY_SOCKET=ns.address, WATCHDOG_USEC=str(WATCHDOG_USEC), **extra)
    return env


def daemon(args: list[str], env: dict[str, str], log: Path):
    """``process`` (sitl.procs) with an environment."""
    return process(args, log, env=env)


# -- a fake autopilot ---------------------------------------------------------------------------------------------
class FakeAutopilot:
    """HEARTBEAT at 1 Hz and RAW_IMU at 100 Hz (a vehicle at rest) over loopback UDP, each switched on and off."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.imu = threading.Event()
        self.heartbeat = threading.Event()
        self.first_heartbeat_at: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        next_tick = t0
        next_hb = t0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.heartbeat.is_set() and now >= next_hb:
                if self.first_heartbeat_at is None:
                    self.first_heartbeat_at = now
                self.conn.mav.heartbeat_send(
                    mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mavlink.MAV_STATE_STANDBY
                )
                next_hb = now + 1.0
            if self.imu.is_set():
                self.conn.mav.raw_imu_send(round((now - t0) * 1e6) + 1_000_000, 0, 0, -1000, 0, 0, 0, 0, 0, 0)
            with contextlib.suppress(Exception):  # the companion's replies: read and dropped
                while self.conn.recv_msg() is not None:
                    pass
            next_tick = max(next_tick + 0.01, now)
            self._stop.wait(max(0.0, next_tick - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()


# -- the units ----------------------------------------------------------------------------------------------------
def _verify(units: list[Path]) -> None:
    if SYSTEMD_ANALYZE is None:
        pytest.skip("systemd-analyze is not installed (Debian: apt-get install systemd)")
    r = subprocess.run([SYSTEMD_ANALYZE, "verify", *map(str, units)], capture_output=True, text=True, timeout=60)
    out = (r.stdout + r.stderr).strip()
    assert r.returncode == 0 and out == "", f"systemd-analyze verify:\n{out}"


def test_install_systemd_writes_units_and_configs_and_they_verify_clean(tmp_path: Path) -> None:
    """`systemd-analyze verify` checks that ExecStart's binary exists, so it runs on the units as installed (the
    venv's absolute `companion` path), not on systemd/*.service as shipped (/opt/companion/.venv/bin/companion)."""
    dest = tmp_path / "root"
    r = subprocess.run([str(BIN / "companion"), "install-systemd", "--dest", str(dest), "--dry-run"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "would write" in r.stdout and not dest.exists()
    r = subprocess.run([str(BIN / "companion"), "install-systemd", "--dest", str(dest)],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "systemctl daemon-reload" in r.stdout and "systemctl enable --now --no-block companion.service" in r.stdout
    units = [dest / "etc/systemd/system" / u for u in UNITS]
    for unit in units:
        exec_lines = [ln for ln in unit.read_text().splitlines() if ln.startswith("ExecStart=")]
        assert exec_lines and all(ln.split()[0] == f"ExecStart={BIN / 'companion'}" for ln in exec_lines), exec_lines
    conf = dest / "etc/companion"
    assert (conf / "companion.toml").read_text() == (ROOT / "config/companion.toml").read_text()
    assert (conf / "camera.toml").read_text() == (ROOT / "config/camera.toml").read_text()
    # A second install keeps the (edited) configuration and rewrites the units.
    (conf / "companion.toml").write_text('vehicle = "mine"\n')
    units[0].write_text("stale")
    r = subprocess.run([str(BIN / "companion"), "install-systemd", "--dest", str(dest)],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0 and "kept" in r.stdout, r.stdout + r.stderr
    assert (conf / "companion.toml").read_text() == 'vehicle = "mine"\n'
    assert units[0].read_text().startswith("#")
    _verify(units)


def test_shipped_units_verify_clean_rendered_with_this_venv(tmp_path: Path) -> None:
    rendered = []
    for u in UNITS:
        text = (ROOT / "systemd" / u).read_text()
        assert "ExecStart=/opt/companion/.venv/bin/companion " in text  # the documented default location
        for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "NoNewPrivileges=yes", "ProtectSystem=strict",
                    "DynamicUser=yes", "DeviceAllow=", "SupplementaryGroups="):  # fmt: skip
            assert key in text, (u, key)
        assert not any(ln.startswith("PrivateDevices") for ln in text.splitlines())  # it would hide the devices
        (tmp_path / u).write_text(render_unit(text, BIN / "companion"))
        rendered.append(tmp_path / u)
    service = (ROOT / "systemd/companion.service").read_text()
    assert "StateDirectory=companion" in service and "RuntimeDirectory=companion" in service
    assert "SupplementaryGroups=dialout" in service
    for group in ("ttyAMA", "ttyTHS", "ttyACM", "ttyUSB", "ttyS"):  # the Pi's, Jetson's, USB CDC and adapters
        assert f"DeviceAllow=char-{group} rw" in service, group
    camera = (ROOT / "systemd/companion-camera.service").read_text()
    assert "DeviceAllow=char-video4linux rw" in camera and "SupplementaryGroups=video" in camera
    _verify(rendered)


def test_verify_would_catch_a_bad_unit(tmp_path: Path) -> None:
    """The check is not vacuous: an unknown key is only a warning for systemd-analyze (exit status 0)."""
    bad = tmp_path / "companion.service"
    bad.write_text(render_unit((ROOT / "systemd/companion.service").read_text(), BIN / "companion") + "Bogus=1\n")
    with pytest.raises(AssertionError, match="Bogus"):
        _verify([bad])


# -- sd_notify ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("abstract", [False, True])
def test_sdnotify_sends_datagrams(abstract: bool) -> None:
    ns = NotifySocket(abstract=abstract)
    try:
        sd = SdNotify({"NOTIFY_SOCKET": ns.address, "WATCHDOG_USEC": "3000000"})
        assert sd.enabled and sd.watchdog_interval_s == pytest.approx(1.5)
        assert sd.ready("up") and sd.watchdog() and sd.status("busy") and sd.extend_timeout(2.5)
        assert not sd.status("busy")  # unchanged: not sent again
        assert sd.stopping()
        ns.wait_for("STOPPING=1", timeout=5)
        assert [m for _, m in ns.snapshot()] == [
            "READY=1\nSTATUS=up",
            "WATCHDOG=1",
            "STATUS=busy",
            "EXTEND_TIMEOUT_USEC=2500000",
            "STOPPING=1\nSTATUS=stopping",
        ]
        assert sd.failures == 0 and sd.sent["READY"] == 1
    finally:
        ns.close()


def test_sdnotify_is_a_no_op_without_socket_and_never_raises(tmp_path: Path) -> None:
    sd = SdNotify({})
    assert not sd.enabled and sd.watchdog_interval_s is None and not sd.ready() and sd.failures == 0
    gone = SdNotify({"NOTIFY_SOCKET": str(tmp_path / "nobody"), "WATCHDOG_USEC": "1000000"})
    assert not gone.ready() and not gone.watchdog() and gone.failures == 2  # counted, not raised
    assert not SdNotify({"NOTIFY_SOCKET": "vsock:2:1234"}).enabled  # not supported: off, with a warning
    other = SdNotify({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid() + 1)})
    assert other.watchdog_interval_s is None  # the watchdog is someone else's
    mine = SdNotify({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())})
    assert mine.watchdog_interval_s == 0.5
    assert SdNotify({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "junk"}).watchdog_interval_s is None


def test_reporter_policy(notify_socket: NotifySocket) -> None:
    """READY once; EXTEND_TIMEOUT while starting normally; WATCHDOG at half the interval only while healthy."""
    state = {"ready": False, "healthy": True, "status": "waiting"}

    def fn(now: float) -> tuple[bool, bool, str]:
        if state["status"] == "boom":
            raise RuntimeError("a bug")
        return state["ready"], state["healthy"], state["status"]

    rep = SystemdReporter(SdNotify({"NOTIFY_SOCKET": notify_socket.address, "WATCHDOG_USEC": "2000000"}), fn)
    t = 1000.0
    sent: list[str] = []

    def run(seconds: float) -> None:
        nonlocal t
        end = t + seconds
        while t < end:
            rep.tick(t)
            t += 0.05
        time.sleep(0.2)
        sent[:] = [m for _, m in notify_socket.snapshot()]

    run(6.0)  # starting: STATUS and EXTEND every 5 s, no READY, no WATCHDOG
    assert sent.count("EXTEND_TIMEOUT_USEC=30000000") == 2 and "STATUS=waiting" in sent
    assert not any("READY" in m or "WATCHDOG" in m for m in sent)
    state.update(healthy=False, status="stuck")
    n = len(sent)
    run(6.0)
    assert "EXTEND_TIMEOUT_USEC=30000000" not in sent[n:]  # a start-up that cannot succeed runs into the timeout
    state.update(ready=True, healthy=True, status="ok")
    n = len(sent)
    run(4.0)  # 4 s at one ping per second
    assert sent[n] == "READY=1\nSTATUS=ok" and sent[n:].count("WATCHDOG=1") in (4, 5)
    state.update(healthy=False, status="filter state not finite")
    n = len(sent)
    run(4.0)
    assert sent[n:] == ["STATUS=filter state not finite"]
    state.update(status="boom")  # a state function that raises: no WATCHDOG, no exception
    n = len(sent)
    run(1.0)
    assert sent[n:] == ["STATUS=state unknown (RuntimeError)"]
    state.update(healthy=True, status="ok")
    n = len(sent)
    run(1.0)
    assert sent[n] == "STATUS=ok" and "WATCHDOG=1" in sent[n:] and "READY=1" not in "".join(sent[n:])


def test_service_state_strings() -> None:
    """In process: what STATUS= says in each state, and which states stop the watchdog (a silent IMU does not:
    the watchdog proves the loop runs, STATUS says the autopilot is silent)."""
    from companion.onboard.service import CompanionService
    from sitl.scenarios import make_scenario, simulate

    from .test_service import _Autopilot, _Conn

    cfg = load_config(None)
    cfg.filter.vision.enabled = False
    cfg.zenoh.enabled = False
    svc = CompanionService(cfg, _Conn())
    ap = _Autopilot(svc)
    now = time.monotonic
    assert svc.systemd_state(now()) == (False, True, f"waiting for autopilot on {cfg.link.url}")
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    ap.feed_bytes(ap.frame(hb))
    assert svc.systemd_state(now()) == (True, True, "autopilot heard, waiting for RAW_IMU")
    sim = simulate(make_scenario("paper", duration_s=3.0), 0, camera=False)
    n_imu = 0
    for _, kind, x in sim.events():
        if kind == 1 and n_imu < 20:
            continue  # GPS after 20 IMU samples: the filter is aligning until then
        ap.feed(kind, x)
        n_imu += kind == 0
        if n_imu == 20:
            assert svc.systemd_state(now()) == (True, True, "aligning: waiting for a 3D GPS fix with velocity")
    ready, healthy, status = svc.systemd_state(now())
    assert ready and healthy and status.startswith("navigating, vision off, heading from_course σ "), status
    assert status.endswith("°")
    svc.nav.cfg.vision.enabled = True
    assert "vision no tracks" in svc.systemd_state(now())[2]
    assert svc.systemd_state(now() + 3.0) == (True, True, "no IMU for 3 s: autopilot off? (no RAW_IMU)")
    assert svc.systemd_state(now() + 30.0)[:2] == (True, True)  # a battery swap: still fed, not restarted
    svc.nav.filter.nav.vel_n_mps = np.full(3, np.nan)
    assert svc.systemd_state(now()) == (True, False, "filter state not finite")
    svc.cfg.zenoh.enabled = True  # enabled but the session never opened: not ready, start-up cannot succeed
    svc.zenoh_open = False
    assert svc.systemd_state(now()) == (False, False, "Zenoh session not open (see the log)")


@pytest.mark.live
def test_companion_run_notifies_systemd(tmp_path: Path, notify_socket: NotifySocket) -> None:
    """`companion run` as systemd starts it: no READY before the autopilot's HEARTBEAT, READY after; WATCHDOG=1
    keeps coming while the IMU is silent for longer than WatchdogSec (an autopilot battery swap: the loop is alive,
    so systemd must not kill it), STATUS says why ("no IMU for N s: autopilot off?"), and says "aligning" again
    when the IMU resumes. Also: the link from $COMPANION_LINK, the resolved configuration logged once, journald
    format, the silence in the health file's counters."""
    ns = notify_socket
    ping_s = WATCHDOG_USEC / 2e6
    port = free_port()
    env = daemon_env(ns, COMPANION_LINK=f"udpin:127.0.0.1:{port}", INVOCATION_ID="0123456789abcdef")
    zenoh_ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    health = tmp_path / "health.json"
    log = tmp_path / "run.log"
    args = [str(BIN / "companion"), "run", "--no-record", "--zenoh-listen", zenoh_ep, "--health-file", str(health)]
    ap = FakeAutopilot(port)
    try:
        with daemon(args, env, log) as p:
            t_up = ns.wait_for("STATUS=", contains="waiting for autopilot", timeout=60)  # imports take a while
            ap.imu.set()  # IMU but no HEARTBEAT yet: the autopilot is not heard
            time.sleep(1.5)
            assert not ns.with_field("READY=1") and not ns.with_field("WATCHDOG=1"), ns.snapshot()
            assert ns.with_field("EXTEND_TIMEOUT_USEC=")  # waiting for the autopilot is not a start-up timeout
            assert "autopilot" in ns.statuses(since=t_up - 1)[-1]
            ap.heartbeat.set()
            t_ready = ns.wait_for("READY=1", timeout=60)  # the navigation core may still be loading: a while
            assert ap.first_heartbeat_at is not None and t_ready > ap.first_heartbeat_at
            ns.wait_for("WATCHDOG=1", since=t_ready, timeout=10)
            time.sleep(4 * ping_s)
            assert len(ns.with_field("WATCHDOG=1", since=t_ready)) >= 3
            assert any(s.startswith("aligning") for s in ns.statuses(since=t_ready - 1e-6)), ns.statuses()

            ap.imu.clear()  # a battery swap: the IMU stops for longer than the watchdog interval; HEARTBEAT goes on
            t_silent = ns.wait_for("STATUS=", since=t_ready, contains="no IMU for", timeout=10)
            assert any("autopilot off?" in s for s in ns.statuses(since=t_ready))
            time.sleep(2 * WATCHDOG_USEC / 1e6 + 1.0)  # longer than WatchdogSec: the old service was killed here
            pings = [t for t, _ in ns.with_field("WATCHDOG=1", since=t_silent)]
            assert len(pings) >= 4, f"WATCHDOG=1 stopped while the IMU was silent: {ns.snapshot()[-10:]}"
            assert ns.statuses(since=t_ready)[-1].startswith("no IMU for")  # the state is what STATUS shows
            assert p.poll() is None

            ap.imu.set()  # resumes
            t_resumed = time.monotonic()
            ns.wait_for("STATUS=", since=t_resumed, contains="aligning", timeout=10)
            ns.wait_for("WATCHDOG=1", since=t_resumed, timeout=10)
            assert p.poll() is None
            p.send_signal(signal.SIGTERM)
            assert p.wait(timeout=15) == 0
        ns.wait_for("STOPPING=1", timeout=5)
    finally:
        ap.close()
    assert "no IMU for" in log.read_text() and "autopilot off?" in log.read_text()  # the STATUSTEXT, logged
    assert json.loads(health.read_text())["service"]["imu.stalled"] == 1  # one episode
    assert len(ns.with_field("READY=1")) == 1
    text = log.read_text()
    assert "Traceback" not in text, text
    lines = [ln for ln in text.splitlines() if ln.strip()]
    # journald format: a priority prefix and no timestamp of our own
    assert all(ln[:3] in ("<2>", "<3>", "<4>", "<6>", "<7>") for ln in lines), lines[:5]
    config_lines = [ln for ln in lines if ln.startswith("<6>companion: configuration: ")]
    assert len(config_lines) == 1, "the resolved configuration is logged once"
    resolved = json.loads(config_lines[0].split("configuration: ", 1)[1])
    assert resolved["link"]["url"] == f"udpin:127.0.0.1:{port}" and resolved["zenoh"]["listen"] == [zenoh_ep]
    assert "sd_notify.failed" not in json.loads(health.read_text())["service"]


@pytest.mark.live
def test_companion_camera_notifies_systemd(tmp_path: Path, notify_socket: NotifySocket) -> None:
    """`companion camera --source sim`: READY once its session is open; WATCHDOG=1 while its loop runs, before
    the first frame and after frames stop too (a camera that is away is a state, not a restart), STATUS says
    which ("waiting for frames", "no frames ... for N s", "tracking")."""
    import zenoh

    from companion.adapters.tracks_codec import encode_image
    from companion.adapters.zenoh_io import ZenohConfig, image_key, open_session

    from .test_camera_worker import scene

    ns = notify_socket
    ping_s = WATCHDOG_USEC / 2e6
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    cfg = tmp_path / "camera.toml"
    cfg.write_text("frame_timeout_s = 1.0\n")
    session: zenoh.Session = open_session(ZenohConfig(listen=[endpoint]))
    pub = session.declare_publisher(image_key("uav1"))
    sending = threading.Event()
    stop = threading.Event()

    def publish() -> None:
        i = 0
        while not stop.wait(0.05):
            if sending.is_set():
                pub.put(encode_image(1_000_000 + 50_000 * i, i, scene(i % 100)))
                i += 1

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    log = tmp_path / "camera.log"
    args = [str(BIN / "companion"), "camera", "--config", str(cfg), "--source", "sim", "--connect", endpoint]
    try:
        with daemon(args, daemon_env(ns), log) as p:
            t_ready = ns.wait_for("READY=1", timeout=60)
            assert wait_until(lambda: pub.matching_status.matching, 10.0), "the worker never subscribed"
            ns.wait_for("WATCHDOG=1", since=t_ready, timeout=10)  # no frame yet: the loop is alive all the same
            assert any("waiting for frames" in s for s in ns.statuses())
            sending.set()
            t_frames = ns.wait_for("STATUS=", since=t_ready, contains="tracking", timeout=10)
            sending.clear()
            t_stalled = ns.wait_for("STATUS=", since=t_frames, contains="no frames", timeout=10)
            time.sleep(3 * ping_s)
            assert len(ns.with_field("WATCHDOG=1", since=t_stalled)) >= 2, "WATCHDOG=1 stopped without frames"
            assert p.poll() is None
            sending.set()
            t_resumed = time.monotonic()
            ns.wait_for("STATUS=", since=t_resumed, contains="tracking", timeout=10)
            p.send_signal(signal.SIGTERM)
            assert p.wait(timeout=10) == 0
        ns.wait_for("STOPPING=1", timeout=5)
    finally:
        stop.set()
        th.join(timeout=2)
        pub.undeclare()
        session.close()
    assert "Traceback" not in log.read_text()


# -- configuration for systemd ------------------------------------------------------------------------------------
def test_state_and_runtime_directories_follow_systemd(tmp_path: Path) -> None:
    cfg = load_config(None)
    assert cfg.state_directory and cfg.recording.directory == str(Path(cfg.state_directory) / "recordings")
    c = load_config(None)
    c.state_directory, c.recording.directory, c.time_offset_file = "", "recordings", ""
    resolve_directories(c, {"STATE_DIRECTORY": "/var/lib/companion", "RUNTIME_DIRECTORY": "/run/companion"})
    assert c.state_directory == "/var/lib/companion"
    assert c.recording.directory == "/var/lib/companion/recordings"
    assert c.time_offset_file == "/run/companion/time_offset.json"  # where the camera worker looks by default
    p = tmp_path / "c.toml"
    p.write_text(f'state_directory = "{tmp_path}"\ntime_offset_file = "/tmp/x.json"\n[recording]\ndirectory = "/r"\n')
    c = load_config(p)
    assert (c.state_directory, c.time_offset_file, c.recording.directory) == (str(tmp_path), "/tmp/x.json", "/r")


def test_state_directory_run_by_hand_is_the_user_data_folder_never_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without systemd: $XDG_DATA_HOME/companion, else ~/.local/share/companion (a relative XDG_DATA_HOME is
    ignored, as the spec says); an explicit value wins. The working directory is never the default."""

    def resolved(env: dict[str, str], state: str = "") -> tuple[str, str]:
        c = load_config(None)
        c.state_directory, c.recording.directory, c.time_offset_file = state, "recordings", ""
        resolve_directories(c, env)
        return c.state_directory, c.recording.directory

    xdg = str(tmp_path / "xdg")
    assert resolved({"XDG_DATA_HOME": xdg}) == (f"{xdg}/companion", f"{xdg}/companion/recordings")
    home = str(tmp_path / "home")
    share = f"{home}/.local/share/companion"
    assert resolved({"HOME": home}) == (share, f"{share}/recordings")
    assert resolved({"HOME": home, "XDG_DATA_HOME": "relative/dir"})[0] == share
    assert resolved({"HOME": home, "XDG_DATA_HOME": xdg, "STATE_DIRECTORY": "/var/lib/companion"})[0] == (
        "/var/lib/companion"
    )
    assert resolved({"XDG_DATA_HOME": xdg}, state="/srv/nav") == ("/srv/nav", "/srv/nav/recordings")
    for env in ({}, {"HOME": home}, {"XDG_DATA_HOME": xdg}):
        assert resolved(env)[0] not in (".", "", os.getcwd())
    # The test-suite itself runs with a throw-away XDG_DATA_HOME (tests/conftest.py), not the user's home.
    assert load_config(None).state_directory == os.path.join(os.environ["XDG_DATA_HOME"], "companion")
    assert "STATE_DIRECTORY" not in os.environ
    # A configuration built in code or from a table (state_directory "" unresolved): params.json is still not
    # written into the working directory.
    from companion.onboard.config import ServiceConfig
    from companion.onboard.params import ParamStore, load_persisted

    monkeypatch.setenv("XDG_DATA_HOME", xdg)
    cfg = ServiceConfig()
    assert cfg.state_directory == "" and ParamStore(cfg).path == Path(xdg) / "companion" / "params.json"
    (Path(xdg) / "companion").mkdir(parents=True)
    (Path(xdg) / "companion" / "params.json").write_text('{"format": 1, "params": {"CMP_ATT_HZ": 20}}')
    assert load_persisted(cfg) == {"CMP_ATT_HZ": 20.0}


@pytest.mark.parametrize(
    ("text", "fragment"),
    [("[imu]\ntimeout_s = 0\n", "'imu.timeout_s'"), ("state_directory = 3\n", "'state_directory'")],
)
def test_new_service_keys_validated(tmp_path: Path, text: str, fragment: str) -> None:
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=fragment):
        load_config(p)


def test_camera_frame_timeout_validated(tmp_path: Path) -> None:
    from companion.camera.config import load_camera_config

    p = tmp_path / "c.toml"
    p.write_text("frame_timeout_s = -1.0\n")
    with pytest.raises(ConfigError, match="'frame_timeout_s'"):
        load_camera_config(p)


# -- logging ------------------------------------------------------------------------------------------------------
def test_journald_logging_format() -> None:
    assert [priority(v) for v in (10, 20, 25, 30, 40, 50)] == [7, 6, 6, 4, 3, 2]
    assert under_systemd({"JOURNAL_STREAM": "8:1234"}) and under_systemd({"INVOCATION_ID": "ab"})
    assert not under_systemd({})
    rec = logging.LogRecord("companion", logging.WARNING, __file__, 1, "two\nlines", None, None)
    assert JournalFormatter().format(rec) == "<4>companion: two\n<4>lines"  # every line keeps the priority
    root = logging.getLogger()
    level = root.level
    try:
        for env, check in (
            ({"JOURNAL_STREAM": "8:1"}, lambda s: s == "<6>companion.test: hello\n<3>companion.test: bad\n"),
            ({}, lambda s: s.splitlines()[0].endswith(" INFO companion.test: hello") and s[:4].isdigit()),
        ):
            buf = io.StringIO()
            h = setup_logging("INFO", env, buf)
            logging.getLogger("companion.test").info("hello")
            logging.getLogger("companion.test").error("bad")
            logging.getLogger("companion.test").debug("hidden")
            assert check(buf.getvalue()), buf.getvalue()
        assert sum(getattr(x, "_companion", False) for x in root.handlers) == 1  # replaced, not stacked
    finally:
        root.removeHandler(h)
        root.setLevel(level)
