"""Zenoh's shared-memory transport as a deliberate choice (companion/adapters/zenoh_io.py): off for the service's
session, on for the simulator's camera images; a receiver with it off maps no pool of its peer's."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import zenoh

from companion.adapters import zenoh_io
from companion.adapters.zenoh_io import ZenohConfig, open_session
from companion.camera.config import CameraWorkerConfig
from companion.onboard.config import load_config

from .e2e_util import free_port

ROOT = Path(__file__).resolve().parents[1]

# A receiving process: subscribes on its own session (shared memory as argv[2] says), reports how many messages
# arrived and its RssShmem [kB] once N have, or after 20 s.
RECEIVER = textwrap.dedent(
    """
    import sys, threading, time
    from companion.adapters.zenoh_io import ZenohConfig, open_session
    ep, shm, n = sys.argv[1], sys.argv[2] == "1", int(sys.argv[3])
    s = open_session(ZenohConfig(listen=[ep], shared_memory=shm))
    got, done = [], threading.Event()
    sub = s.declare_subscriber("t/x", lambda m: (got.append(len(m.payload.to_bytes())), len(got) >= n and done.set()))
    print("ready", flush=True)
    done.wait(20)
    status = open("/proc/self/status").read()
    shmem = next(int(l.split()[1]) for l in status.splitlines() if l.startswith("RssShmem:"))
    sub.undeclare()
    s.close()
    print(len(got), min(got, default=0), shmem, flush=True)
    """
)


def _received(receiver_shm: bool, n: int = 20, size: int = 32 * 1024) -> tuple[int, int, int]:
    """(messages received, smallest size, receiver's RssShmem kB) after ``n`` messages of ``size`` bytes from a
    publisher with shared memory on (as the simulator's)."""
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    p = subprocess.Popen(
        [sys.executable, "-c", RECEIVER, ep, "1" if receiver_shm else "0", str(n)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        pub_s = open_session(ZenohConfig(connect=[ep], shared_memory=True))
        try:
            pub = pub_s.declare_publisher("t/x")
            deadline = time.monotonic() + 20
            while not pub_s.info.peers_zid() and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)  # the subscriber's declaration reaches us
            for _ in range(n):
                pub.put(bytes(size))
                time.sleep(0.01)
            out = p.communicate(timeout=30)[0].split()
            pub.undeclare()
        finally:
            pub_s.close()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    got, smallest, shmem = map(int, out)
    return got, smallest, shmem


@pytest.mark.live
def test_receiver_with_shared_memory_off_maps_no_pool() -> None:
    """The service's case: track messages over 3 KiB from the simulator (shared memory on) arrive over TCP, and
    the service's RssShmem stays at nothing; with shared memory on in the receiver too (the control), the
    sender's 16 MiB pool is mapped into it: the check can fail."""
    got, smallest, shmem = _received(receiver_shm=False)
    assert (got, smallest) == (20, 32 * 1024)
    assert shmem < 1024, shmem
    got, _, shmem = _received(receiver_shm=True)
    assert got == 20
    assert shmem > 8 * 1024, shmem


def test_open_session_sets_the_shared_memory_key(monkeypatch) -> None:
    seen: list[zenoh.Config] = []
    monkeypatch.setattr(zenoh_io.zenoh, "open", lambda conf: seen.append(conf) or "session")
    for shm in (False, True):
        assert open_session(ZenohConfig(shared_memory=shm)) == "session"
        assert json.loads(seen[-1].get_json("transport/shared_memory/enabled")) is shm
    assert ZenohConfig().shared_memory is False  # off unless asked for (Zenoh's own default is on)


def test_defaults_service_off_camera_worker_on() -> None:
    assert load_config(None).zenoh.shared_memory is False
    assert load_config(ROOT / "config" / "companion.toml").zenoh.shared_memory is False
    assert CameraWorkerConfig().zenoh.session_config().shared_memory is True
    from companion.camera.config import load_camera_config

    assert load_camera_config(ROOT / "config" / "camera.toml").zenoh.session_config().shared_memory is True


@pytest.mark.parametrize("value", ["yes", 1])
def test_shared_memory_must_be_a_boolean(value) -> None:
    from companion.onboard.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match=r"zenoh\.shared_memory"):
        config_from_dict({"zenoh": {"shared_memory": value}})


@pytest.mark.parametrize("shm", [False, True])
def test_the_service_session_follows_zenoh_shared_memory(monkeypatch, shm: bool) -> None:
    from companion.onboard.daemon import open_zenoh
    from companion.onboard.service import CompanionService

    class Session:
        def declare_subscriber(self, key, callback):
            return "subscriber"

    seen: list[ZenohConfig] = []
    monkeypatch.setattr(zenoh_io, "open_session", lambda conf: seen.append(conf) or Session())
    cfg = load_config(None)
    cfg.zenoh.shared_memory = shm
    assert open_zenoh(CompanionService(cfg))[1] == "subscriber"
    (conf,) = seen
    assert conf.shared_memory is shm and conf.connect_timeout_ms == -1 and conf.listen == cfg.zenoh.listen
