"""The service's health as the outside sees it: the health file (``health()``), the periodic health line
(``summary()``), systemd's STATUS= (``systemd_state()``) and the :class:`~companion.onboard.health.Snapshot` the fleet
publisher and the ground station read. Every derived fact comes from ``companion.onboard.health``.

:class:`HealthReport` reads the service's public state only (counters, navigator, link, rates, latencies)."""

from __future__ import annotations

import math
import time

import numpy as np

from companion.nav import kernel
from companion.onboard.health import (
    Nav,
    Snapshot,
    Svc,
    age_text,
    gps_rejected,
    imu_dropped,
    mavlink_bad,
)


def _stats(values) -> dict | None:
    return None if not values else {"median": float(np.median(values)), "p99": float(np.percentile(values, 99))}


class HealthReport:
    def __init__(self, svc) -> None:
        self.svc = svc

    # -- derived facts at one host time ---------------------------------------------------------------------
    def vision_active(self) -> bool:
        f = self.svc.nav.filter
        return self.svc.vision.active(None if f is None else f.time_s)

    def rates_hz(self, now: float) -> dict[str, float]:
        """IMU samples and our outputs per second of host time over the last window (0 once they stop)."""
        return {k: r.rate(now) for k, r in self.svc.rates.items()}

    def ages_s(self, now: float) -> dict[str, float | None]:
        """Host seconds since the last IMU sample, ATTITUDE and VISION_POSITION_ESTIMATE (None: never)."""
        return {k: r.age_s(now) for k, r in self.svc.rates.items()}

    def snapshot(self, now: float) -> Snapshot:
        svc = self.svc
        c, nc = svc.counters, svc.nav.counters
        f = svc.nav.filter
        rates = self.rates_hz(now)
        lat = sorted(svc.clock.latency_ms)
        return Snapshot(
            link_up=svc.link_up,
            autopilot_heard=svc.target_system is not None,
            system_id=svc.target_system or 0,
            healthy=svc.healthy(),
            active=svc.active(),
            vision_enabled=bool(svc.cfg.zenoh.enabled and svc.cfg.filter.vision.enabled),
            vision_active=self.vision_active(),
            imu_rate_hz=rates["imu"],
            attitude_hz=rates["ATTITUDE"],
            vision_position_hz=rates["VISION_POSITION_ESTIMATE"],
            imu_age_s=svc.rates["imu"].age_s(now),
            imu_received=nc[Nav.IMU_RECEIVED],
            imu_dropped=imu_dropped(c, nc),
            gps_fused=nc[Nav.GPS_POS_FUSED],
            gps_rejected=gps_rejected(c, nc),
            tracks_received=c[Svc.TRACKS_RECEIVED],
            vision_fused=nc[Nav.VISION_FUSED],
            mavlink_bad=mavlink_bad(c),
            resets=svc.nav.reset_counter,
            link_lost=c[Svc.LINK_LOST],
            latency_median_ms=lat[len(lat) // 2] if lat else math.nan,
            time_s=None if f is None else f.time_s,
        )

    # -- the health file ------------------------------------------------------------------------------------
    def health(self) -> dict:
        svc = self.svc
        est = svc.nav.estimate()
        now = time.monotonic()
        live = svc.host_clock
        return {
            "service": dict(svc.counters),
            "navigator": dict(svc.nav.counters),
            "imu_rate_hz": self.rates_hz(now)["imu"],
            "imu_message": {"name": svc.ingest.message, "chosen_by": svc.imu.chosen_by},
            "output_rates_hz": {k: v for k, v in self.rates_hz(now).items() if k != "imu"},
            # Host seconds since the last of each (None: never, or a replay)
            "ages_s": self.ages_s(now) if live else None,
            "latency_ms": _stats(svc.clock.latency_ms),
            "processing_ms": _stats(svc.clock.processing_ms),
            "reset_counter": svc.nav.reset_counter,
            "kernel": kernel.STATUS,  # "numba <version>", or "python: <why the compiled one is not in use>"
            "initialized": svc.nav.initialized,
            "healthy": svc.healthy(),
            "active": svc.active(),
            # Host seconds the IMU has been silent beyond imu.timeout_s (autopilot off?), else None
            "imu_silent_s": svc.imu_silent_s(now) if live else None,
            "sd_yaw_deg": None if est is None else math.degrees(float(est.sd_euler_rad[2])),
            "vision_latency_ms": _stats(svc.clock.vision_latency_ms),
            "vision_active": self.vision_active(),
            "imu_dropped": imu_dropped(svc.counters, svc.nav.counters),
            "aid_sources": {
                k: {"time_s": v.time_s, "fused": v.fused, "reason": v.reason, "test_ratio": v.test_ratio}
                for k, v in svc.nav.last_status.items()
            },
            "link": self.link_health(),
            "recording": None if svc.rec is None else svc.rec.state(),
            "queues": self.queue_sizes(),
            "heading": self.heading_health(),
        }

    def heading_health(self) -> dict:
        """Where the heading comes from and how well it is known (tilt only until a source gives it)."""
        svc = self.svc
        hd, gsf = svc.nav.heading, svc.nav.gsf
        return {
            "source": hd.source,  # unknown (tilt only), from_vision, from_gsf, from_prior, from_course
            "sd_deg": math.degrees(hd.sd_rad) if math.isfinite(hd.sd_rad) else None,
            "since_s": hd.since_s,
            "outputs_held": svc.counters[Svc.TX_HELD_HEADING],
            "gsf_yaw_deg": math.degrees(gsf.yaw_rad) if gsf.started else None,
            "gsf_sd_deg": math.degrees(gsf.sd_rad) if gsf.started else None,
        }

    def queue_sizes(self) -> dict[str, int]:
        """Sizes of the buffers that live as long as the process (each capped in code; bench/soak.py checks them)."""
        svc = self.svc
        nav = svc.nav
        return {
            "nav.pending": len(nav._pending),
            "nav.statuses": len(nav.statuses),
            "nav.events": len(nav.events),
            **svc.clock.queue_sizes(),
            "counter_names": len(svc.counters) + len(nav.counters),
        }

    def link_health(self) -> dict:
        """The autopilot link: up or not, and on UDP the receive buffer the kernel granted (bytes, as getsockopt
        reports it) against the one asked for, and the datagrams it dropped because that buffer was full; on udpin
        the address answered and what came from elsewhere (``AutopilotUdp.peer_health``)."""
        svc = self.svc
        conn = svc.conn
        rcvbuf = getattr(conn, "rcvbuf", None)
        out: dict = {"url": svc.cfg.link.url, "up": svc.link_up}
        if rcvbuf is not None:  # a link opened by mavlink_io.open_link
            from companion.adapters.mavlink_io import udp_drops

            drops = udp_drops(conn.port) if svc.link_up else None
            out |= {"rcvbuf_bytes": rcvbuf["granted"], "rcvbuf_requested_bytes": rcvbuf["requested"]}
            out |= {"rcvbuf_capped": rcvbuf["capped"], "udp_drops": drops}
        if hasattr(conn, "peer_health"):
            out |= conn.peer_health()
        return out

    # -- the health line ------------------------------------------------------------------------------------
    def summary(self, now: float) -> str:
        """One line: rates over the last host-time window (0 once a stream stops) and, for a stream silent
        longer than ``imu.timeout_s``, how long ago it was last seen."""
        svc = self.svc
        nc, c = svc.nav.counters, svc.counters
        est = svc.nav.estimate()
        rates, ages = self.rates_hz(now), self.ages_s(now)
        stale = svc.cfg.imu.timeout_s

        def since(key: str) -> str:
            age = ages[key]
            return f" (last {age_text(age)})" if age is not None and age > stale else ""

        lat = f"{np.median(svc.clock.latency_ms):.1f}ms" if svc.clock.latency_ms else "-"
        parts = [
            f"imu {rates['imu']:.0f}Hz rx {nc[Nav.IMU_RECEIVED]} drop {imu_dropped(c, nc)}{since('imu')}",
            f"gps fused {nc[Nav.GPS_POS_FUSED]} rej {gps_rejected(c, nc)}",
            f"bad {c[Svc.MAVLINK_BAD_DATA]}+{c[Svc.MAVLINK_BAD_CRC]} crc",
            f"att {rates['ATTITUDE']:.0f}Hz{since('ATTITUDE')}",
            f"vpe {rates['VISION_POSITION_ESTIMATE']:.0f}Hz{since('VISION_POSITION_ESTIMATE')}",
            f"latency {lat}",
            f"resets {svc.nav.reset_counter}",
            f"tracks {c[Svc.TRACKS_RECEIVED]} vision fused {nc[Nav.VISION_FUSED]}",
        ]
        if est is not None and not est.heading_known:
            parts.append("heading unknown (tilt only)")
        elif est is not None:
            parts.append(f"yaw {math.degrees(est.euler_rad[2]):.1f}±{math.degrees(est.sd_euler_rad[2]):.2f}°")
        tr = " ".join(
            f"{k} {v.test_ratio:.2f}" for k, v in sorted(svc.nav.last_status.items()) if v.test_ratio == v.test_ratio
        )
        if tr:
            parts.append("test ratio " + tr)
        return " | ".join(parts)

    # -- systemd ---------------------------------------------------------------------------------------------
    def systemd_state(self, now: float) -> tuple[bool, bool, str]:
        """(ready, healthy, status) for systemd (``adapters.sdnotify.SystemdReporter``). Ready once the autopilot
        was heard and the Zenoh session is open (or Zenoh is off). Healthy (WATCHDOG=1) means this loop runs and
        its state is sound (finite filter): a silent autopilot (battery swap, cable out) is a state that STATUS=
        names, not a reason for systemd to kill and restart the service, which would not bring the IMU back."""
        svc = self.svc
        cfg = svc.cfg
        link = "" if svc.link_up else f", link {cfg.link.url} lost, reconnecting"
        if svc.target_system is None:
            return False, True, f"waiting for autopilot on {cfg.link.url}{link}"
        if cfg.zenoh.enabled and not svc.zenoh_open:
            return False, False, "Zenoh session not open (see the log)"
        ours = svc.ingest.message
        if svc.imu.instead is not None:
            ours += f" ({svc.imu.instead} arrives instead: see imu.message)"
        if not math.isfinite(now - svc.last_imu_host):
            return True, True, f"autopilot heard, waiting for {ours}{link}"
        silent = svc.imu_silent_s(now)
        if silent is not None:
            return True, True, f"no IMU for {silent:.0f} s: autopilot off? (no {ours}){link}"
        f = svc.nav.filter
        if f is None:
            return True, True, "aligning: waiting for a 3D GPS fix with velocity"
        if not f.healthy():
            return True, False, "filter state not finite"
        vision = "off"
        if svc.nav.cfg.vision.enabled:
            if self.vision_active():
                vision = "on"
            else:
                last = svc.last_track_t
                vision = "no tracks" if last is None or f.time_s - last > svc.TRACK_GAP_S else "not fused"
        hd = svc.nav.heading
        if not hd.known:
            return True, True, f"tilt only, heading unknown (outputs held), vision {vision}"
        return True, True, f"navigating, vision {vision}, heading {hd.source} σ {math.degrees(hd.sd_rad):.2f}°"
