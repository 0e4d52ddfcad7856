"""The health model in process: rates that fall to 0 when a stream stops, ages, one severity for the log and the
ground station, the derived facts ("dropped", GPS rejected, vision active) read alike by every consumer, and the
ground station wired through an interface instead of monkey-patching the service."""

from __future__ import annotations

import logging

import pytest

from companion.adapters.mavlink_io import mavlink
from companion.onboard.health import HostRate, Severity, VisionActivity, nav_active

from .fake_clock import HostClock
from .test_service import _gps_ins_service, _sent


def _fly(monkeypatch, duration: float = 12.0):
    """A GPS/INS service fed ``duration`` s of the paper flight, one sample per 10 ms of (fake) host time."""
    import companion.onboard.host_clock as host_clock_module
    import companion.onboard.service as service_module

    clock = HostClock()
    monkeypatch.setattr(service_module, "time", clock)
    monkeypatch.setattr(host_clock_module, "time", clock)
    svc, conn, ap, sim = _gps_ins_service(duration)
    for t, kind, x in sim.events():
        clock.ns = round((1000.0 + t) * 1e9)
        ap.feed(kind, x)
    return svc, conn, ap, clock


def test_health_line_rates_fall_to_zero_and_say_how_long_ago_when_the_autopilot_stops(monkeypatch) -> None:
    """The operator's report: twenty seconds after the autopilot stopped, the health line still read
    ``imu 100Hz … att 20Hz vpe 30Hz``. Rates are over a window of host time: 0 once the stream stops, with the
    age of the last sample."""
    svc, _, _, clock = _fly(monkeypatch)
    last = clock.monotonic()
    line = svc.report.summary(last)
    assert line.startswith("imu 100Hz") and "att 50Hz" in line and "vpe 30Hz" in line, line
    assert "ago" not in line
    line = svc.report.summary(last + 2.0)  # the operator's bar: 0 Hz and the age within 2 s of the stop
    assert line.startswith("imu 0Hz rx ") and "(last 2.0 s ago)" in line and "att 0Hz" in line, line
    stopped = last + 20.3
    line = svc.report.summary(stopped)
    assert line.startswith("imu 0Hz rx ") and "(last 20.3 s ago) | gps" in line, line
    assert "att 0Hz (last 20.3 s ago)" in line and "vpe 0Hz (last 20.3 s ago)" in line, line
    snap = svc.report.snapshot(stopped)  # what the fleet publishes
    assert (snap.imu_rate_hz, snap.attitude_hz, snap.vision_position_hz) == (0.0, 0.0, 0.0)
    assert snap.imu_age_s == pytest.approx(20.3)


def test_host_rate_counts_over_its_window_and_decays() -> None:
    r = HostRate(window_s=2.0)
    assert r.rate(10.0) == 0.0 and r.age_s(10.0) is None
    for i in range(100):  # 50 Hz for 2 s
        r.add(10.0 + i * 0.02)
    assert r.rate(12.0) == pytest.approx(50.0, rel=0.03)
    assert r.rate(13.0) == pytest.approx(25.0, rel=0.05)  # half the window without events
    assert r.rate(14.5) == 0.0 and r.age_s(14.5) == pytest.approx(14.5 - 11.98)


def test_a_warning_to_the_ground_station_is_a_warning_in_the_log(monkeypatch, caplog) -> None:
    """ "no IMU for 1.0 s" went to the GCS as a WARNING but to the log at INFO: one severity for both."""
    svc, conn, _, _ = _fly(monkeypatch, duration=5.0)
    base = svc.last_imu_host
    n = len(conn.sink.buf)
    with caplog.at_level(logging.DEBUG, logger="companion"):
        svc.fault_watch.tick(base + 3.0)
    (st,) = [m for m in _sent(conn, n) if m.get_type() == "STATUSTEXT"]
    assert st.severity == mavlink.MAV_SEVERITY_WARNING and "no IMU for 3.0 s" in st.text
    (rec,) = [r for r in caplog.records if "no IMU for 3.0 s" in r.getMessage()]
    assert rec.levelno == logging.WARNING
    assert [Severity(s).log_level for s in (3, 4, 5, 6)] == [logging.ERROR, logging.WARNING, logging.INFO, 20]


def test_gps_rejected_and_dropped_mean_the_same_in_the_health_line_and_the_fleet(monkeypatch) -> None:
    """Fixes without a 3D fix are refused by the adapter (service counter ``gps.no_3d_fix``): the health line
    counted only the navigator's, the fleet both. One definition now."""
    svc, _, ap, clock = _fly(monkeypatch, duration=8.0)
    from sitl.scenarios import make_scenario, simulate

    sim = simulate(make_scenario("paper", duration_s=12.0), 0, camera=False)
    n = 0
    for t, kind, x in sim.events():
        if kind == 1 and t > 8.5:
            ap.feed_bytes(ap.gps(x, fix_type=0))
            n += 1
    assert n > 0 and svc.counters["gps.no_3d_fix"] == n
    now = clock.monotonic()
    snap = svc.report.snapshot(now)
    assert snap.gps_rejected >= n
    assert f"rej {snap.gps_rejected} " in svc.report.summary(now) + " "
    assert f"drop {snap.imu_dropped} " in svc.report.summary(now)
    assert svc.health()["imu_dropped"] == snap.imu_dropped


def test_vision_active_is_one_fact_for_fleet_ground_station_and_health() -> None:
    """Vision active: a vision update fused within ``diagnostics.vision_lost_s`` of sensor time. The fleet used
    2 s, the ground station 5 s, systemd "tracks arriving": between 2 and 5 s they disagreed."""
    v = VisionActivity(5.0)
    assert not v.active(10.0)
    v.update(1, 10.0)
    assert v.active(13.0) and v.active(15.0) and not v.active(15.1)
    v.update(1, 14.0)  # the same count: no new fusion
    assert not v.active(15.1) and v.silent_s(15.1) == pytest.approx(5.1)
    v.reset()
    assert not v.active(10.5)
    assert nav_active(True, 0.01) and not nav_active(False, 0.01) and not nav_active(True, None)


def test_ground_station_listens_to_aid_records_without_replacing_the_services_sink() -> None:
    """``gcs.bind`` chained itself into ``status_sink`` (monkey-patching the service); it registers as a
    listener now and the sink the caller set stays the one it set."""
    from companion.onboard.gcs import GroundStation
    from companion.onboard.params import ParamStore

    svc, _, ap, sim = _gps_ins_service(8.0)
    mine: list = []
    svc.status_sink = mine.append
    ground = GroundStation(svc.cfg, ParamStore(svc.cfg))
    heard: list = []
    ground.diagnostics.on_status = heard.append  # what the ground station does with a record is test_gcs's business
    ground.bind(svc)
    assert svc.status_sink == mine.append
    svc.ground = None  # the service is not routing through it: only the aid-record interface is under test
    for _, kind, x in sim.events():
        ap.feed(kind, x)
    assert mine and heard == mine


def test_statustext_severity_is_the_navigators_own_level() -> None:
    """Each navigator event carries its level (the core's EventLevel, MAV_SEVERITY's numbering): the service sends
    and logs it at that severity, never one guessed back from the text."""
    from companion.nav.types import EventLevel, NavEvent

    svc, _, _, _ = _gps_ins_service(1.0)
    said: list[tuple[str, int]] = []
    svc.say = lambda text, severity=Severity.INFO, **_: said.append((text, int(severity)))
    svc.nav.events.append(NavEvent("heading from gsf: 10.0° ± 2.0°", EventLevel.WARNING))
    svc.nav.events.append(NavEvent("reset: commanded by 255:190", EventLevel.NOTICE))
    svc.nav.reset("filter diverged", EventLevel.ERROR)
    svc.drain_events()
    assert said == [("heading from gsf: 10.0° ± 2.0°", Severity.WARNING),
                    ("reset: commanded by 255:190", Severity.NOTICE),
                    ("reset: filter diverged", Severity.ERROR)]  # fmt: skip


def _counter_keys(tree) -> list[tuple[int, object]]:
    """(line, key) of every ``<...>counters[key]`` and ``c[key]`` subscript in ``tree`` whose key is a string
    literal or a formatted string."""
    import ast

    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Subscript):
            continue
        v = node.value
        name = v.attr if isinstance(v, ast.Attribute) else v.id if isinstance(v, ast.Name) else ""
        if (name.endswith("counters") or name == "c") and isinstance(node.slice, ast.Constant | ast.JoinedStr):
            key = node.slice.value if isinstance(node.slice, ast.Constant) else "<formatted>"
            out.append((node.lineno, key))
    return out


def test_the_services_counter_names_are_typed_once_in_health() -> None:
    """Every counter the onboard code and the adapters count is a member of ``Svc``, ``Nav`` or ``Gcs`` (or one of
    the families formatted from a name given at run time, written in one place each), never a string literal
    typed at the point of counting: a literal there is a second definition that a reader can miss."""
    import ast
    from pathlib import Path

    from companion.adapters.gcs_endpoint import EndpointCounter
    from companion.onboard.health import GCS_ENDPOINT_PREFIX, Gcs, Nav, Svc

    root = Path(__file__).resolve().parents[1] / "companion"
    typed = {str(m) for enum in (Svc, Nav, Gcs) for m in enum}
    families = {  # file → the formatted keys it may count (a family: its name comes from the input)
        "onboard/service.py": 1,  # <source>.<ingest reason>
        "onboard/fleet_publisher.py": 1,  # fleet.<kind>
        "onboard/tracks_in.py": 1,  # tracks.<decode reason>
    }
    found = []
    for path in sorted([*root.glob("onboard/*.py"), *root.glob("adapters/*.py"), root / "onboard/recording.py"]):
        rel = path.relative_to(root).as_posix()
        keys = _counter_keys(ast.parse(path.read_text()))
        formatted = [line for line, k in keys if k == "<formatted>"]
        assert len(formatted) <= families.get(rel, 0), f"{rel}:{formatted}: a counter name formatted here"
        found += [f"{rel}:{line} counts {k!r}" for line, k in keys if k != "<formatted>" and k not in typed]
    assert not found, "\n".join(found)
    assert len(typed) > 80  # the enums were read
    # the endpoint's counters (the boundary's, after the prefix) and the ground station's own: one meaning a name
    endpoint = {GCS_ENDPOINT_PREFIX + m for m in EndpointCounter}
    assert endpoint.isdisjoint(typed), sorted(endpoint & typed)


def test_the_counter_scan_reports_a_literal() -> None:
    """The scan above sees a literal counter name and a formatted one (it can fail)."""
    import ast

    tree = ast.parse('self.counters["gcs.new_thing"] += 1\nc[f"rx.{t}"] += 1\nx["a.b"] = 1\n')
    assert _counter_keys(tree) == [(1, "gcs.new_thing"), (2, "<formatted>")]
