"""A fleet over Zenoh: what each companion publishes for the ground, the ground router, and the fleet viewer.

- ``companion.onboard.fleet_publisher.FleetPublisher`` runs in the periodic part of ``companion run``:
  ``companion/<vehicle>/nav/estimate``
  (:class:`NavEstimate`, ``fleet.estimate_hz``) and ``companion/<vehicle>/health`` (:class:`HealthSummary`,
  ``fleet.health_hz``), protobuf (``companion/proto/fleet.proto``), congestion control DROP, low priority: a slow
  radio link loses fleet messages, it never holds up the service.
- ``companion router``: a Zenoh session in router mode on explicit endpoints (what ``zenohd`` does, without its
  plugins). Vehicles reach it with ``zenoh.connect``; the viewer connects to it as a client.
- ``companion fleet``: subscribes to ``companion/*/nav/estimate`` and ``companion/*/health`` and shows one row per
  vehicle; a vehicle that falls silent is shown stale, and forgotten only after ``--forget-after`` seconds.

The viewer opens a Zenoh *client* session: a router forwards a peer's data to its clients, not to other peers
that are not meshed with the publisher (Zenoh 1.x), and a client also works straight against one vehicle's
session.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

from companion.adapters.fleet_codec import (  # noqa: F401  (the codec's names, re-exported for the viewer's users)
    DEFAULT_ENDPOINT,
    ESTIMATE_PATTERN,
    HEALTH_PATTERN,
    SCHEMA_VERSION,
    FleetDecodeError,
    HealthSummary,
    NavEstimate,
    decode_estimate,
    decode_health,
    estimate_message,
)
from companion.onboard.health import nav_active

log = logging.getLogger("companion.ground.fleet")

# -- the viewer's state ----------------------------------------------------------------------------------------
@dataclass
class _Vehicle:
    est: NavEstimate | None = None
    est_rx: float = -math.inf
    health: HealthSummary | None = None
    health_rx: float = -math.inf
    last_seq: int = 0
    lost: int = 0  # estimate sequence gaps

    @property
    def last_rx(self) -> float:
        return max(self.est_rx, self.health_rx)


class FleetState:
    """The vehicles heard, fed from Zenoh callbacks (any thread), read by the display. Times are monotonic s."""

    def __init__(self, stale_after_s: float = 3.0, forget_after_s: float = 300.0) -> None:
        self.stale_after_s = stale_after_s
        self.forget_after_s = forget_after_s
        self.bad: Counter[str] = Counter()
        self._v: dict[str, _Vehicle] = {}
        self._lock = threading.Lock()

    def _decoded(self, kind: str, decode, payload: bytes):
        """``decode(payload)``, or None with the reason counted as ``<kind>.<reason>``."""
        try:
            return decode(payload)
        except FleetDecodeError as e:
            with self._lock:
                self.bad[f"{kind}.{e.reason}"] += 1
            return None

    def on_estimate(self, payload: bytes, now: float) -> None:
        m = self._decoded("estimate", decode_estimate, payload)
        if m is None:
            return
        with self._lock:
            v = self._v.setdefault(m.vehicle, _Vehicle())
            if m.seq < v.last_seq:  # the companion restarted (or an old message): start counting afresh
                v.last_seq = 0
            if v.last_seq and m.seq > v.last_seq + 1:
                v.lost += m.seq - v.last_seq - 1
            v.last_seq = max(v.last_seq, m.seq)
            v.est, v.est_rx = m, now

    def on_health(self, payload: bytes, now: float) -> None:
        m = self._decoded("health", decode_health, payload)
        if m is None:
            return
        with self._lock:
            v = self._v.setdefault(m.vehicle, _Vehicle())
            v.health, v.health_rx = m, now

    def rows(self, now: float) -> list[dict[str, Any]]:
        """One plain row per vehicle, sorted by name (the table's and ``--json``'s content)."""
        with self._lock:
            for name in [n for n, v in self._v.items() if now - v.last_rx > self.forget_after_s]:
                del self._v[name]
            items = sorted(self._v.items())
            return [_row(name, v, now, self.stale_after_s) for name, v in items]


def _row(name: str, v: _Vehicle, now: float, stale_after_s: float) -> dict[str, Any]:
    e, h = v.est, v.health
    age = now - v.last_rx
    stale = age > stale_after_s
    r: dict[str, Any] = {
        "vehicle": name,
        "age_s": round(age, 3),
        "stale": stale,
        "initialized": bool(e is not None and e.initialized),
        "healthy": bool(e.healthy) if e is not None else bool(h is not None and h.healthy),
        "vision_enabled": bool(e is not None and e.vision_enabled),
        "vision_active": bool(e is not None and e.vision_active),
        "lost": v.lost,
    }
    keys = ("time_s", "lat_deg", "lon_deg", "alt_m", "vel_ned_mps", "speed_mps", "course_deg", "roll_deg")
    keys += ("pitch_deg", "yaw_deg", "sd_roll_deg", "sd_pitch_deg", "sd_yaw_deg", "sd_pos_ned_m", "reset_counter")
    r.update(dict.fromkeys(keys))
    if e is not None and e.initialized:
        vn, ve, vd = e.vel_n_mps, e.vel_e_mps, e.vel_d_mps
        r.update(
            time_s=e.time_usec * 1e-6,
            lat_deg=e.lat_deg,
            lon_deg=e.lon_deg,
            alt_m=e.alt_m,
            vel_ned_mps=[vn, ve, vd],
            speed_mps=math.hypot(vn, ve),
            course_deg=math.degrees(math.atan2(ve, vn)) % 360.0,
            roll_deg=math.degrees(e.roll_rad),
            pitch_deg=math.degrees(e.pitch_rad),
            yaw_deg=math.degrees(e.yaw_rad) % 360.0,
            sd_roll_deg=math.degrees(e.sd_roll_rad),
            sd_pitch_deg=math.degrees(e.sd_pitch_rad),
            sd_yaw_deg=math.degrees(e.sd_yaw_rad),
            sd_pos_ned_m=[e.sd_pos_n_m, e.sd_pos_e_m, e.sd_pos_d_m],
            reset_counter=e.reset_counter,
        )
    r["health"] = None
    if h is not None:
        r["health"] = {
            "age_s": round(now - v.health_rx, 3),
            "link_up": h.link_up,
            "autopilot_heard": h.autopilot_heard,
            "system_id": h.system_id,
            "imu_rate_hz": h.imu_rate_hz,
            "imu_received": h.imu_received,
            "imu_dropped": h.imu_dropped,
            "gps_fused": h.gps_fused,
            "gps_rejected": h.gps_rejected,
            "tracks_received": h.tracks_received,
            "vision_fused": h.vision_fused,
            "mavlink_bad": h.mavlink_bad,
            "resets": h.resets,
            "link_lost": h.link_lost,
            "attitude_hz": h.attitude_hz,
            "vision_position_hz": h.vision_position_hz,
            "latency_median_ms": h.latency_median_ms if math.isfinite(h.latency_median_ms) else None,
        }
    r["state"] = _state(r)
    return r


def _state(r: dict[str, Any]) -> str:
    h = r["health"]
    if r["stale"]:
        return "STALE"
    if h is not None and not h["link_up"]:
        return "link down"
    if h is not None and not h["autopilot_heard"]:
        return "no autopilot"
    if not r["initialized"]:
        return "waiting"  # for GPS and motion
    if not r["healthy"]:
        return "unhealthy"
    s = "active" if nav_active(r["healthy"], math.radians(r["sd_yaw_deg"])) else "standby"
    return s + (" +vision" if r["vision_active"] else "")


# -- the table -------------------------------------------------------------------------------------------------
_COLUMNS = (  # title, width, right-aligned
    ("VEHICLE", 10, False), ("AGE", 6, True), ("LAT", 11, True), ("LON", 12, True), ("ALT m", 7, True),
    ("SPD m/s", 7, True), ("ROLL", 6, True), ("PITCH", 6, True), ("YAW", 6, True), ("σYAW", 6, True),
    ("IMU Hz", 6, True), ("LOST", 5, True), ("STATE", 16, False),
)  # fmt: skip


def _age(s: float) -> str:
    if s < 10.0:
        return f"{s:.1f}s"
    if s < 600.0:
        return f"{s:.0f}s"
    return f"{s / 60.0:.0f}m"


def _num(v: float | None, fmt: str, unit: str = "") -> str:
    return "-" if v is None else format(v, fmt) + unit


def format_table(rows: list[dict[str, Any]], header: str = "") -> str:
    """The rows as a fixed-width text table (no colours: it reads the same in a log)."""

    def line(cells: list[str]) -> str:
        return "  ".join(
            c.rjust(w) if right else c.ljust(w) for c, (_, w, right) in zip(cells, _COLUMNS, strict=True)
        ).rstrip()

    out = [header] if header else []
    out.append(line([c[0] for c in _COLUMNS]))
    for r in rows:
        h = r["health"] or {}
        out.append(
            line(
                [
                    r["vehicle"],
                    _age(r["age_s"]),
                    _num(r["lat_deg"], ".6f"),
                    _num(r["lon_deg"], ".6f"),
                    _num(r["alt_m"], ".1f"),
                    _num(r["speed_mps"], ".1f"),
                    _num(r["roll_deg"], ".1f", "°"),
                    _num(r["pitch_deg"], ".1f", "°"),
                    _num(r["yaw_deg"], ".1f", "°"),
                    _num(r["sd_yaw_deg"], ".2f", "°"),
                    _num(h.get("imu_rate_hz"), ".0f"),
                    str(r["lost"]),
                    r["state"],
                ]
            )
        )
    if not rows:
        out.append("(no vehicle heard yet)")
    return "\n".join(out)


# -- the commands ----------------------------------------------------------------------------------------------
def _stop_event() -> threading.Event:
    import signal

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _check_endpoints(eps: list[str], opt: str) -> str | None:
    import re

    for ep in eps:
        if not re.fullmatch(r"[a-z0-9]+/[^\s]+", ep):
            return f"{opt} {ep!r} must look like tcp/127.0.0.1:7447"
    return None


def run_router(args) -> int:
    """``companion router``: a router-mode Zenoh session until SIGINT/SIGTERM."""
    stop = _stop_event()
    listen = args.listen or [DEFAULT_ENDPOINT]
    connect = args.connect or []
    err = _check_endpoints(listen, "--listen") or _check_endpoints(connect, "--connect")
    if err is None and not args.status_interval > 0:
        err = "--status-interval must be positive"
    if err:
        print(f"companion: error: {err}", file=sys.stderr)
        return 2
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from companion.adapters.zenoh_io import ZenohConfig, open_session

    try:
        session = open_session(ZenohConfig("router", list(listen), list(connect)))
    except ValueError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    try:
        log.info("router %s listening on %s%s", session.zid(), ", ".join(listen),
                 f", connecting to {', '.join(connect)}" if connect else "")  # fmt: skip
        last = None
        while not stop.wait(min(1.0, args.status_interval)):
            now = time.monotonic()
            if last is not None and now - last < args.status_interval:
                continue
            last = now
            peers, routers = len(list(session.info.peers_zid())), len(list(session.info.routers_zid()))
            log.info("router: %d peer(s), %d other router(s) connected", peers, routers)
    finally:
        session.close()
    log.info("router stopped")
    return 0


def run_fleet(args) -> int:
    """``companion fleet``: the live table (or JSON lines) of every vehicle heard."""
    stop = _stop_event()
    connect = args.connect or [DEFAULT_ENDPOINT]
    err = _check_endpoints(connect, "--connect")
    duration = args.duration
    if args.once and duration is None:
        duration = 3.0
    for name, v in (("--duration", duration), ("--interval", args.interval), ("--stale-after", args.stale_after)):
        if err is None and v is not None and not (math.isfinite(v) and v > 0):
            err = f"{name} must be positive"
    if err is None and not args.forget_after > args.stale_after:
        err = "--forget-after must be larger than --stale-after"
    if err:
        print(f"companion: error: {err}", file=sys.stderr)
        return 2
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from companion.adapters.zenoh_io import ZenohConfig, open_session

    state = FleetState(args.stale_after, args.forget_after)
    start = time.monotonic()
    end = math.inf if duration is None else start + duration
    tty = sys.stdout.isatty() and not args.json and not args.once
    session = subs = None
    warned = False
    try:
        # A client's open blocks until it reaches an endpoint: try for a second at a time, so a router that is
        # not up yet delays the table but never hangs the command. Once open, Zenoh reconnects by itself.
        while session is None and not stop.is_set() and time.monotonic() < end:
            try:
                session = open_session(ZenohConfig("client", [], list(connect), connect_timeout_ms=1000))
            except ValueError as e:
                if not warned:
                    log.warning("%s; retrying", e)
                    warned = True
                stop.wait(min(0.5, max(0.0, end - time.monotonic())))
        if session is None:
            if not stop.is_set():
                print(f"companion: fleet: cannot reach {', '.join(connect)}", file=sys.stderr)
                return 1
            return 0
        subs = [
            session.declare_subscriber(pattern, lambda s, feed=feed: feed(s.payload.to_bytes(), time.monotonic()))
            for pattern, feed in ((ESTIMATE_PATTERN, state.on_estimate), (HEALTH_PATTERN, state.on_health))
        ]
        log.info("fleet: client of %s, subscribed to %s and %s", ", ".join(connect), ESTIMATE_PATTERN, HEALTH_PATTERN)
        seen: set[str] = set()
        next_show = time.monotonic() + (duration if args.once else min(args.interval, 1.0))
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_show or now >= end:
                rows = state.rows(now)
                seen.update(r["vehicle"] for r in rows)
                _show(rows, args, tty, connect, now - start, state.bad)
                next_show = now + args.interval
                if args.once or now >= end:
                    break
            stop.wait(max(0.0, min(next_show, end) - time.monotonic()))
    finally:
        for sub in subs or ():
            try:
                sub.undeclare()
            except Exception as e:  # the session may be closing
                log.debug("undeclare: %s", e)
        if session is not None:
            session.close()
    if duration is not None and not seen and not stop.is_set():
        print("companion: fleet: no vehicle heard", file=sys.stderr)
        return 1
    return 0


def _show(rows: list[dict[str, Any]], args, tty: bool, connect: list[str], t: float, bad: Counter) -> None:
    if args.json:
        for r in rows:
            print(json.dumps({"t_s": round(t, 3), **r}), flush=True)
        return
    bad_s = f", {sum(bad.values())} undecodable" if bad else ""
    header = f"fleet via {', '.join(connect)}: {len(rows)} vehicle(s){bad_s}, t {t:.0f} s"
    text = format_table(rows, header)
    if tty:
        sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")  # home, clear: a live table without a curses dependency
        sys.stdout.flush()
    else:
        print(text + "\n", flush=True)
