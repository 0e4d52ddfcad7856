"""The onboard half of the fleet: what ``companion run`` publishes for the ground over Zenoh.

``companion/<vehicle>/nav/estimate`` (``NavEstimate``, ``fleet.estimate_hz``) and ``companion/<vehicle>/health``
(``HealthSummary``, ``fleet.health_hz``), protobuf (``companion/proto/fleet.proto``), congestion control DROP, low
priority: a slow radio link loses fleet messages, it never holds up the service. The ground side (router, viewer,
decoding) is ``companion.ground.fleet``."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from typing import Any

from companion.adapters.fleet_codec import SCHEMA_VERSION, HealthSummary, estimate_message
from companion.onboard.health import Snapshot, Svc

log = logging.getLogger(__name__)


class FleetPublisher:
    """Publishes the service's estimate and health summary at their configured rates.

    Called from the periodic part of the service loop (:meth:`tick`), never from the per-sample path. It reads
    the service through ``snapshot(now)`` (``HealthReport.snapshot``) and ``estimate()``, and counts into
    ``counters``. ``put`` with congestion control DROP does not block: on a congested link Zenoh drops it.
    """

    def __init__(
        self,
        session,
        cfg,
        counters: Counter[str],
        snapshot: Callable[[float], Snapshot],
        estimate: Callable[[], Any],
    ) -> None:
        import zenoh

        from companion.adapters.zenoh_io import estimate_key, health_key

        self.cfg = cfg.fleet
        self.vehicle = cfg.vehicle
        self.counters = counters
        self._snapshot, self._estimate = snapshot, estimate
        self._seq = {"estimate": 0, "health": 0}
        self._next = {"estimate": 0.0, "health": 0.0}
        self._pubs = {}
        enc = zenoh.Encoding.APPLICATION_PROTOBUF
        for kind, key, schema in (
            ("estimate", estimate_key(self.vehicle), "companion.v1.NavEstimate"),
            ("health", health_key(self.vehicle), "companion.v1.HealthSummary"),
        ):
            self._pubs[kind] = session.declare_publisher(
                key,
                encoding=enc.with_schema(schema),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_LOW,  # behind anything the vehicle itself needs on a shared link
            )
        log.info(
            "fleet: %s at %g Hz, %s at %g Hz",
            estimate_key(self.vehicle),
            self.cfg.estimate_hz,
            health_key(self.vehicle),
            self.cfg.health_hz,
        )

    def tick(self, now: float) -> None:
        """Publish whatever is due at host monotonic time ``now``."""
        for kind, hz, payload in (
            ("estimate", self.cfg.estimate_hz, self.estimate_payload),
            ("health", self.cfg.health_hz, self.health_payload),
        ):
            if now < self._next[kind]:
                continue
            self._next[kind] = now + 1.0 / hz
            try:
                data = payload(now)
            except Exception as e:  # a bug here must not stop the service: count it, say it once
                self.counters[Svc.FLEET_ERROR] += 1
                if self.counters[Svc.FLEET_ERROR] == 1:
                    log.exception("fleet %s not published: %s", kind, e)
                continue
            self._put(kind, data)

    def _put(self, kind: str, payload: bytes) -> None:
        try:
            self._pubs[kind].put(payload)
            self.counters[f"fleet.{kind}"] += 1
        except Exception as e:  # a closing session: count, never stop the service
            self.counters[Svc.FLEET_PUT_ERROR] += 1
            log.debug("fleet put failed: %s", e)

    def _next_seq(self, kind: str) -> int:
        self._seq[kind] += 1
        return self._seq[kind]

    def estimate_payload(self, now: float) -> bytes:
        s = self._snapshot(now)
        return estimate_message(
            self.vehicle,
            self._next_seq("estimate"),
            self._estimate(),
            healthy=s.healthy,
            vision_enabled=s.vision_enabled,
            vision_active=s.vision_active,
            reset_counter=s.resets,
        ).SerializeToString()

    def health_payload(self, now: float) -> bytes:
        s = self._snapshot(now)
        m = HealthSummary(
            version=SCHEMA_VERSION,
            vehicle=self.vehicle,
            seq=self._next_seq("health"),
            time_usec=max(0, round(s.time_s * 1e6)) if s.time_s is not None else 0,
            link_up=s.link_up,
            autopilot_heard=s.autopilot_heard,
            system_id=s.system_id,
            healthy=s.healthy,
            imu_rate_hz=s.imu_rate_hz,
            imu_received=s.imu_received,
            imu_dropped=s.imu_dropped,
            gps_fused=s.gps_fused,
            gps_rejected=s.gps_rejected,
            tracks_received=s.tracks_received,
            vision_fused=s.vision_fused,
            mavlink_bad=s.mavlink_bad,
            resets=s.resets,
            link_lost=s.link_lost,
            attitude_hz=s.attitude_hz,
            vision_position_hz=s.vision_position_hz,
            latency_median_ms=s.latency_median_ms,
        )
        return m.SerializeToString()

    def close(self) -> None:
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception as e:  # the session may already be closing
                log.debug("fleet undeclare: %s", e)
        self._pubs.clear()
