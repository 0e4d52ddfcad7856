"""The rules the test-suite keeps itself to (tests/conftest.py)."""

from __future__ import annotations

import subprocess
import sys

import pytest


def test_a_live_process_in_an_unmarked_test_is_refused() -> None:
    """A process in its own session (how sitl.procs.process starts the simulator, the service, the camera worker)
    from a test not marked ``live`` would run beside other tests on the two cores: refused before it starts."""
    with pytest.raises(RuntimeError, match=r"mark it @pytest\.mark\.live"):
        subprocess.Popen([sys.executable, "-c", "pass"], start_new_session=True)
    subprocess.run([sys.executable, "-c", "pass"], check=True)  # a short child process is fine


@pytest.mark.live
def test_a_live_test_may_start_one(request: pytest.FixtureRequest) -> None:
    p = subprocess.Popen([sys.executable, "-c", "pass"], start_new_session=True)
    assert p.wait(timeout=60) == 0
    assert any(m.name == "xdist_group" and m.args == ("live",) for m in request.node.iter_markers())
