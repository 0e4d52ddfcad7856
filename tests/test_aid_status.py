"""One typed status record per aid-source update (PX4 EKF2's EstimatorAidSource): the reasons are named in one
place (:data:`companion.nav.types.AidReason`), and every update of a source writes exactly one record."""

from __future__ import annotations

import ast
import dataclasses
import math
from collections import Counter
from functools import lru_cache
from pathlib import Path

import numpy as np

from companion.nav.config import FilterConfig, VisionConfig
from companion.nav.navigator import Navigator
from companion.nav.types import AID_REASONS, AID_SOURCES, AidStatus, GpsFix
from sitl.scenarios import SimRun, make_scenario, simulate

NAV = Path(__file__).resolve().parents[1] / "companion" / "nav"


@lru_cache(maxsize=1)
def _sim() -> SimRun:
    return simulate(make_scenario("paper", duration_s=12.0), seed=3, camera=True)


def _run(until_s: float = math.inf) -> tuple[Navigator, list[AidStatus]]:
    """The simulated flight (vision on) through a navigator, keeping every status record."""
    nav = Navigator(FilterConfig(vision=VisionConfig(enabled=True)))
    sim = _sim()
    out: list[AidStatus] = []
    for _, kind, item in sim.events():
        if item.time_s > until_s:
            break
        (nav.imu, nav.gps, nav.frame)[kind](item)
        out += nav.pop_statuses()
    return nav, out


def _reason_literals() -> list[tuple[str, int, str]]:
    """(file, line, string) of each reason the core writes literally: AidStatus(source, t, fused, REASON, ...),
    reason=..., the solutions' (ok, REASON, ...) and vision_measurement's `return None, REASON, ...`."""
    found = []
    for path in sorted(NAV.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            args: list[ast.expr] = []
            if isinstance(node, ast.Call):
                name = getattr(node.func, "id", getattr(node.func, "attr", ""))
                if name == "AidStatus" and len(node.args) >= 4:
                    args.append(node.args[3])
                    src = node.args[0]  # a named source, or a Measurement's (typed AidSource)
                    if (
                        not (isinstance(src, ast.Constant) and src.value in AID_SOURCES)
                        and ast.unparse(src) != "meas.source"
                    ):
                        found.append((path.name, node.lineno, f"source {ast.unparse(node.args[0])}"))
                elif name in ("EpipolarSolution", "MotionSolution") and len(node.args) >= 2:
                    args.append(node.args[1])
                elif name == "fail" and node.args:
                    args.append(node.args[0])
                args += [k.value for k in node.keywords if k.arg == "reason"]
            elif isinstance(node, ast.Return) and isinstance(node.value, ast.Tuple) and len(node.value.elts) == 4:
                args.append(node.value.elts[1])
            found += [
                (path.name, a.lineno, a.value) for a in args if isinstance(a, ast.Constant) and isinstance(a.value, str)
            ]
    return found


def test_every_reason_the_core_writes_is_named_in_one_place() -> None:
    found = _reason_literals()
    assert len(found) > 20  # the scan sees the core's records (so an empty list of offenders means something)
    unnamed = [f for f in found if f[2] not in AID_REASONS | {"ok"}]
    assert not unnamed, unnamed


def test_one_record_per_update_of_each_source() -> None:
    """Every fix taken after initialization gives one gps_pos and one gps_vel record, every frame one vision
    record; each record's reason is a named one and its counter "<source>.<reason>" counts it."""
    nav, statuses = _run()
    c = nav.counters
    per_source = Counter(s.source for s in statuses)
    pending = Counter(type(item).__name__ for _, _, item in nav._pending)  # not yet due at the end of the run
    fixes = c["gps.received"] - c["gps.waiting_for_motion"] - c["filter.initialized"] - pending["GpsFix"]
    assert per_source["gps_pos"] == per_source["gps_vel"] == fixes > 8
    assert per_source["vision"] == c["frame.received"] - c["frame.before_init"] - pending["TrackFrame"] > 50
    for s in statuses:
        assert s.source in AID_SOURCES and s.reason in AID_REASONS, s
        assert s.fused == s.reason.startswith("fused"), s
        if s.fused or s.reason == "gated":  # the gate was evaluated: innovation, its variance and the ratio
            assert len(s.innovation) == len(s.innovation_var) > 0 and math.isfinite(s.test_ratio), s
    by_counter = Counter(f"{s.source}.{s.reason}" for s in statuses)
    assert all(c[k] == n for k, n in by_counter.items()), (by_counter, c)


def test_a_stale_fix_writes_one_record_per_source() -> None:
    """A fix older than gps.max_delay_s is one "stale" record for position and one for velocity, and is the
    sources' latest status (as a fused one would be)."""
    nav, _ = _run(until_s=6.0)
    old = next(f for t, f in _sim().gps if t >= 4.0)
    assert isinstance(old, GpsFix) and nav.filter is not None
    assert nav.filter.time_s - old.time_s > nav.cfg.gps.max_delay_s
    nav.gps(dataclasses.replace(old, time_s=old.time_s + 1e-3))  # a fresh time: not a duplicated message
    got = nav.pop_statuses()
    assert [(s.source, s.reason, s.fused) for s in got] == [("gps_pos", "stale", False), ("gps_vel", "stale", False)]
    assert nav.last_status["gps_pos"] is got[0] and nav.last_status["gps_vel"] is got[1]
    assert nav.counters["gps.stale"] == 1
    # Without velocity the fix feeds the position alone: one record.
    nav.gps(dataclasses.replace(old, time_s=old.time_s + 2e-3, vel_n_mps=np.array([np.nan, np.nan, np.nan])))
    assert [(s.source, s.reason) for s in nav.pop_statuses()] == [("gps_pos", "stale")]
