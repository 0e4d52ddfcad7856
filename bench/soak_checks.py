"""The soak's verdict and its table: what a clean hour through the live chain must show (the criteria, each check
of :func:`checks`) and :func:`summary`, the table bench/soak.py prints. Split from bench/soak.py, which flies."""

from __future__ import annotations

import re

from companion.onboard.health import Nav, Svc, rx, tx

RSS_LIMIT_MB_PER_HOUR = 5.0  # the bar: RSS growth after warm-up over one simulated hour
SHMEM_LIMIT_MB = 1.0  # no shared-memory pool mapped into the service (zenoh.shared_memory = false)
OUTPUTS = ("ATTITUDE", "VISION_POSITION_ESTIMATE")
# Counters that stay zero on a clean link (service / navigator health).
# The names are companion/onboard/health.py's (StrEnum: each member is its counter string).
ZERO_SERVICE = (
    Svc.MAVLINK_BAD_DATA, Svc.MAVLINK_BAD_CRC, Svc.MAVLINK_PARSE_ERROR, Svc.IMU_ABSURD, Svc.IMU_MALFORMED,
    Svc.GPS_MALFORMED, Svc.GPS_NO_3D_FIX, Svc.TRACKS_TIME_FAR, Svc.TRACKS_GAP, Svc.TRACKS_SILENT, Svc.TX_ERROR,
    Svc.IMU_RATE_LOW, Svc.FLEET_ERROR, Svc.FLEET_PUT_ERROR, Svc.TIMESYNC_NO_CLOCK,
)  # fmt: skip
ZERO_NAV = (
    Nav.IMU_MALFORMED, Nav.IMU_DUPLICATE, Nav.IMU_OUT_OF_ORDER, Nav.IMU_GAP, Nav.IMU_TIME_BACKWARD,
    Nav.IMU_TIME_FORWARD, Nav.GPS_MALFORMED, Nav.GPS_DUPLICATE, Nav.GPS_STALE, Nav.GPS_LOST, Nav.PENDING_OVERFLOW,
    Nav.FILTER_RESET, Nav.FILTER_DIVERGED, Nav.FRAME_MALFORMED,
)  # fmt: skip
# Once the simulator has stopped the service notices: no IMU for imu.timeout_s (and over TCP the peer's EOF).
AT_END = {Svc.IMU_STALLED: 1, Svc.LINK_LOST: 1}
# The STATUSTEXT a clean flight sends (the simulator logs each with its sim time); anything else fails. Over TCP
# the service starts first and connects on a retry: "link up again". A GPS fix rejected by the χ² gate is flagged
# too; how many may be is the gps_gated check's business.
EXPECTED_TEXT = re.compile(
    r"companion: (initialized from GPS|vision fusing|origin |autopilot link up again|GPS (position|velocity) rejected)"
)
KNOWN_TRACKS = ("tracks.received", "tracks.superseded")  # any other tracks.* counter fails tracks_clean
# Counter names that may first appear late in a clean flight: statistics of the aid sources, superseded tracks
# (their own checks bound them), AT_END's, and over TCP the STATUSTEXT the service tries to send about the lost
# link (tx.link_down).
LATE_NAMES = re.compile(
    r"(vision|gps_pos|gps_vel)\.|tracks\.superseded$|imu\.stalled$|link\.(lost|reopen_failed)$|tx\.link_down$"
)
# The service hands track messages to its loop latest-wins: one that arrives while the loop is still busy with the
# one before (a backlog of IMU datagrams after the process was not scheduled) replaces it and is counted. On this
# shared 2-core machine (load 6–10 from other work) that is 2–7% at 2–3× real time.
MAX_SUPERSEDED = 0.10


def checks(res: dict, duration: float, max_superseded: float = MAX_SUPERSEDED) -> dict[str, dict]:
    """Each criterion by id: {"what": text, "ok": bool, "detail": ...}."""
    c: dict[str, dict] = {}
    s, h = res.get("score") or {}, res.get("health") or {}
    svc, nav = h.get("service", {}), h.get("navigator", {})
    sent = s.get("sent") or {}

    def add(key: str, what: str, ok: object, detail: object = None) -> None:
        c[key] = {"what": what, "ok": bool(ok), "detail": detail}

    add("exit", "processes exit 0", res["exit"] == {"sitl": 0, "companion": 0}, res["exit"])
    add("duration", "flew the whole duration", (s.get("duration_s") or 0) >= duration - 0.01, s.get("duration_s"))
    add("drained", "service had read everything before it was stopped", res.get("drained_before_stop"))
    imu = (sent.get("RAW_IMU"), svc.get(rx("RAW_IMU")), nav.get(Nav.IMU_RECEIVED))
    add("imu_received", "every RAW_IMU received (sent = service rx = navigator)", imu[0] and len(set(imu)) == 1, imu)
    gps = (sent.get("GPS_RAW_INT"), svc.get(rx("GPS_RAW_INT")), nav.get(Nav.GPS_RECEIVED))
    add("gps_received", "every GPS_RAW_INT received", gps[0] and len(set(gps)) == 1, gps)
    link = h.get("link") or {}
    if res["args"]["link"] == "udp":
        add(
            "udp_drops",
            "UDP receive buffer granted as asked, no datagram dropped by the kernel",
            link.get("rcvbuf_capped") is False and link.get("udp_drops") == 0,
            {k: link.get(k) for k in ("rcvbuf_bytes", "rcvbuf_requested_bytes", "rcvbuf_capped", "udp_drops")},
        )
    pub = (s.get("camera") or {}).get("published")
    got, sup = svc.get("tracks.received", 0), svc.get("tracks.superseded", 0)
    add(
        "tracks_accounted",
        "every track message handled or superseded (latest wins)",
        pub is not None and pub == got + sup,
        {"published": pub, "handled": got, "superseded": sup},
    )
    add(
        "tracks_superseded",
        f"track messages superseded ≤ {max_superseded:.0%}",
        pub and sup <= max_superseded * pub,
        {"superseded": sup, "fraction": sup / pub if pub else None},
    )
    bad = {
        k: v
        for k, v in svc.items()
        if (k in ZERO_SERVICE and v and not k.startswith("tracks.")) or v > AT_END.get(k, v)
    } | {f"nav.{k}": v for k, v in nav.items() if k in ZERO_NAV and v}
    add(
        "no_errors",
        "no bad frames, IMU/GPS drops, gaps, overflows or resets",
        not bad and h.get("reset_counter") == 0 and nav.get("filter.initialized") == 1,
        bad or "none",
    )
    tbad = {
        k: v for k, v in svc.items() if k.startswith("tracks.") and v and (k in ZERO_SERVICE or k not in KNOWN_TRACKS)
    }
    add(
        "tracks_clean",
        "no track message undecodable, stamped far from IMU time, or a silence of 1 s",
        not tbad,
        tbad or "none",
    )
    unexpected = {t: n for t, n in (res.get("statustext") or {}).items() if not EXPECTED_TEXT.match(t)}
    add(
        "statustext", "no STATUSTEXT but initialization, origin and vision fusing", not unexpected, unexpected or "none"
    )
    n_fix = nav.get("gps.received") or 0
    gated = nav.get("gps_pos.gated", 0) + nav.get("gps_vel.gated", 0)
    # χ² gate at 0.9999: one false alarm per 10,000 fixes and measurement expected; allow 3 + 0.2% of the fixes.
    add("gps_gated", "GPS rejections within the gate's false-alarm rate", gated <= 3 + 0.002 * n_fix,
        {"gated": gated, "fixes": n_fix})  # fmt: skip
    fused, vgated = nav.get("vision.fused", 0), nav.get("vision.gated", 0)
    # A keyframe pair per 16.5 m of baseline at 11 m/s: one per 1.5 s (2,210 fused in the hour); χ² gate at 0.999.
    add(
        "vision",
        "vision fused throughout (≥ 1 per 2 s), gated ≤ 1%",
        fused >= duration / 2.0 and vgated <= 0.01 * fused + 3,
        {k[7:]: v for k, v in nav.items() if k.startswith("vision.")},
    )
    rates = s.get("rates_hz") or {}
    ra, rv = rates.get("ATTITUDE"), rates.get("VISION_POSITION_ESTIMATE")
    add(
        "rates_received",
        "ATTITUDE 50 Hz, VISION_POSITION_ESTIMATE 30 Hz as the autopilot receives them (sim time, ±0.5%)",
        ra is not None and rv is not None and abs(ra - 50.0) <= 0.25 and abs(rv - 30.0) <= 0.15,
        {"ATTITUDE": ra, "VISION_POSITION_ESTIMATE": rv},
    )
    o = (res.get("outputs") or {}).get("rates") or {}
    oa, ov = (o.get("ATTITUDE") or {}), (o.get("VISION_POSITION_ESTIMATE") or {})
    ok = oa.get("rate_hz") is not None and ov.get("rate_hz") is not None
    ok = ok and abs(oa["rate_hz"] - 50.0) <= 0.05 and abs(ov["rate_hz"] - 30.0) <= 0.03
    add(
        "rates_sent",
        "sent on their own stamps at 50 / 30 Hz (±0.1%), no interval over 1.5 periods",
        ok and oa["max_interval_ms"] <= 30.0 and ov["max_interval_ms"] <= 50.0,
        {"ATTITUDE": oa, "VISION_POSITION_ESTIMATE": ov},
    )
    r = res.get("rss") or {}
    vm, sh = r.get("rss"), r.get("shmem")
    add(
        "rss",
        f"VmRSS growth after warm-up ≤ {r.get('limit_mb') or 0:.2f} MB",
        vm is not None and vm["growth_mb"] <= r["limit_mb"],
        vm or r,
    )
    add(
        "shmem",
        f"no shared-memory pool mapped into the service (RssShmem ≤ {SHMEM_LIMIT_MB:g} MB)",
        sh is not None and sh["peak_mb"] <= SHMEM_LIMIT_MB,
        sh or r,
    )
    b = res.get("buffers") or {}
    late = [k for k in b.get("new_counter_names_after_warmup", []) if not LATE_NAMES.match(k.removeprefix("nav."))]
    add(
        "counter_names",
        "no new counter names after warm-up (but aid-source statistics)",
        b.get("after_warmup") and not late,
        b.get("new_counter_names_after_warmup"),
    )
    qa, caps = b.get("queues_max_after_warmup"), queue_caps()
    over = {k: (v, caps.get(k)) for k, v in (qa or {}).items() if k in caps and v > caps[k]}
    # Every buffer at or under its cap in every snapshot (the full ones sit at it), and the queue of measurements
    # waiting for the IMU to reach their time stays short.
    add(
        "buffers",
        "service and navigator buffers within their caps (health 'queues')",
        qa is not None and not over and qa.get("nav.pending", 0) <= 8,
        {"max_after_warmup": qa, "caps": caps, "over": over} if qa is not None else "no 'queues' in health",
    )
    ou = res.get("outputs") or {}
    if "identical" in ou:
        add(
            "replay",
            "replay identical to live (every ATTITUDE and VISION_POSITION_ESTIMATE)",
            ou["identical"],
            {"outputs": ou["live_outputs"], "mismatches": ou["mismatches"], "first": ou["first_mismatch"]},
        )
    elif res.get("replay") is not None:
        add("replay", "replay identical to live", False, res.get("replay"))
    add("one_recording", "one recording file", len(res.get("recordings", [])) == 1, res.get("recordings"))
    return c


def queue_caps() -> dict[str, int]:
    """The caps of the buffers in the service's health ``queues``, read from a service built as ``companion run``
    builds it (so a changed maxlen is followed)."""
    from companion.onboard.config import load_config
    from companion.onboard.service import CompanionService

    svc = CompanionService(load_config(None))
    return {
        "nav.pending": svc.nav.MAX_PENDING,
        "nav.statuses": svc.nav.statuses.maxlen,
        "nav.events": svc.nav.events.maxlen,
        **svc.clock.caps(),
    }


# ---- the table --------------------------------------------------------------------------------------------------
def _f(x, fmt: str = ".2f", unit: str = "") -> str:
    return "—" if x is None else f"{x:{fmt}}{unit}"


def _growth(g: dict | None) -> str:
    if not g:
        return "—"
    return (f"{g['warmup_mb']:.1f} → {g['end_mb']:.1f} MB: {g['growth_mb']:+.2f} MB (peak {g['peak_growth_mb']:+.2f}, "
            f"fit {g['slope_mb_per_sim_hour']:+.2f} MB/sim h)")  # fmt: skip


def summary(res: dict) -> str:
    s, r, h, fl = res.get("score") or {}, res.get("rss") or {}, res.get("health") or {}, res["args"]
    svc, nav, link = h.get("service", {}), h.get("navigator", {}), h.get("link") or {}
    a, lat = s.get("attitude") or {}, s.get("latency_ms") or {}
    o, rates = (res.get("outputs") or {}).get("rates") or {}, s.get("rates_hz") or {}
    cam, b = s.get("camera") or {}, res.get("buffers") or {}
    rows = [
        ("machine", f"{res['machine']}, load average {res['load_avg'][1]:.1f} (5 min, at the end)"),
        (
            "flight",
            f"paper scenario {fl['minutes']:g} min, IMU {fl['imu_rate_hz']:g} Hz, ideal tracks 10 Hz, "
            f"{fl['link'].upper()} loopback, speed-up {fl['speedup']:g}, seed {fl['seed']}",
        ),
        (
            "duration sim / wall",
            f"{_f(s.get('duration_s'), '.0f', ' s')} / {_f(s.get('wall_s'), '.0f', ' s')} "
            f"(×{_f(s.get('speedup'), '.2f')})",
        ),
        (
            "service CPU",
            f"{_f(r.get('cpu_percent'), '.0f', ' % of a core')}, "
            f"{_f(r.get('cpu_s_per_sim_s'), '.3f', ' CPU s per sim s')}",
        ),
        (
            "VmRSS at start / after the stream",
            f"{_f(r.get('start_mb'), '.1f')} / {_f(r.get('after_stream_mb'), '.1f')} MB",
        ),
        (f"VmRSS after warm-up (sim {_f(r.get('warmup_at_sim_s'), '.0f')} s)", _growth(r.get("rss"))),
        ("  RssAnon", _growth(r.get("anon"))),
        ("  RssShmem", _growth(r.get("shmem"))),
        (
            "IMU sent / received / integrated",
            f"{(s.get('sent') or {}).get('RAW_IMU')} / {svc.get('rx.RAW_IMU')} / {nav.get('imu.received')}",
        ),
        (
            "GPS received / fused / gated",
            f"{nav.get('gps.received')} / {nav.get('gps_pos.fused')} / "
            f"{nav.get('gps_pos.gated', 0)} pos, {nav.get('gps_vel.gated', 0)} vel",
        ),
        (
            "tracks published / handled / superseded",
            f"{cam.get('published')} / {svc.get('tracks.received')} / {svc.get('tracks.superseded', 0)}",
        ),
        ("vision", ", ".join(f"{k[7:]} {v}" for k, v in sorted(nav.items()) if k.startswith("vision."))),
    ]
    for kind in OUTPUTS:
        ok = o.get(kind) or {}
        gap = _f(ok.get("max_interval_ms"), ".1f", " ms")
        sent = f"{_f(rates.get(kind), '.2f')} / {_f(ok.get('rate_hz'), '.3f')} Hz (max interval {gap})"
        rows.append((f"{kind}: received / sent on stamps", sent))
    rows += [
        (
            "attitude RMS r / p / y (t ≥ 20 s)",
            f"{_f(a.get('roll_rms_deg'), '.3f')}° / {_f(a.get('pitch_rms_deg'), '.3f')}°"
            f" / {_f(a.get('yaw_rms_deg'), '.3f')}° (max |yaw| {_f(a.get('yaw_abs_max_deg'), '.2f')}°)",
        ),
        (
            "velocity / position RMS",
            f"{_f(s.get('velocity_rms_mps'), '.3f', ' m/s')} / {_f(s.get('position_rms_m'), '.2f', ' m')}",
        ),
        ("RAW_IMU → estimate latency", f"median {_f(lat.get('median'), '.1f')} ms, p99 {_f(lat.get('p99'), '.1f')} ms"),
    ]
    if "rcvbuf_bytes" in link:
        rows.append(("UDP receive buffer / kernel drops", f"{link['rcvbuf_bytes'] // 1024} KiB (asked "
                     f"{link['rcvbuf_requested_bytes'] // 1024} KiB) / {link.get('udp_drops')}"))  # fmt: skip
    if b.get("rates_per_sim_s"):
        main = (rx("RAW_IMU"), rx("GPS_RAW_INT"), Svc.TRACKS_RECEIVED, tx("ATTITUDE"), tx("VISION_POSITION_ESTIMATE"))
        per = b["rates_per_sim_s"]
        rows.append(("counters per sim s after warm-up", ", ".join(f"{k} {per[k]:.2f}" for k in main if k in per)))
    if b.get("queues_max_after_warmup"):
        rows.append(
            ("queues, max after warm-up", ", ".join(f"{k} {v}" for k, v in b["queues_max_after_warmup"].items()))
        )
    ou = res.get("outputs") or {}
    if "identical" in ou:
        rows.append(("replay identical", f"{'yes' if ou['identical'] else 'NO'}: {ou['live_outputs']} outputs, "
                     f"{ou['mismatches']} differ (replay {_f(res['replay']['wall_s'], '.0f', ' s')})"))  # fmt: skip
    w = max(len(k) for k, _ in rows)
    lines = [f"{k:<{w}}  {v}" for k, v in rows] + [""]
    for key, ch in res["checks"].items():
        lines.append(
            f"[{'ok' if ch['ok'] else 'FAIL'}] {key}: {ch['what']}" + ("" if ch["ok"] else f": {ch['detail']}")
        )
    return "\n".join(lines)
