"""What the ground station is told about the estimate beyond the outputs: NAMED_VALUE_FLOAT (heading σ, the latest
vision inliers and NIS, the GPS position NIS) and "vision fusing" / "vision lost" as "vision active" (the one
definition, ``health.VisionActivity``) turns on and off."""

from __future__ import annotations

import math

from companion.adapters.mavlink_dialect import mavlink
from companion.nav.types import AidStatus
from companion.onboard.gcs_api import ServiceHooks

M = mavlink
_NIS_NAME = {"vision": "CMP_VISNIS", "gps_pos": "CMP_GPSNIS"}  # aid source → its NAMED_VALUE_FLOAT


class Diagnostics:
    """``tick(now)`` from the service's loop; ``on_status`` for every aid-source record (a status listener)."""

    def __init__(self, diagnostics_cfg, svc: ServiceHooks | None = None) -> None:
        self.cfg = diagnostics_cfg
        self.svc = svc
        self._next_nval = 0.0
        self.vision_announced = False  # "vision fusing" said, "vision lost" not yet
        self._latest: dict[str, tuple[float, float]] = {}  # NAMED_VALUE_FLOAT name → (sensor time, value)
        self._nval_t: float | None = None

    def tick(self, now: float) -> None:
        nav = self.svc.nav
        self._vision_state(nav)
        hz = self.cfg.named_value_hz
        if hz > 0 and now >= self._next_nval:
            self._next_nval = now + 1.0 / hz
            self._named_values(nav)

    def _vision_state(self, nav) -> None:
        f = nav.filter
        if f is None:
            return
        vision = self.svc.vision
        active = vision.active(f.time_s)
        if active and not self.vision_announced:
            self.vision_announced = True
            self.svc.say("vision fusing", M.MAV_SEVERITY_NOTICE)
        elif self.vision_announced and not active:
            self.vision_announced = False
            silent = vision.silent_s(f.time_s)
            if silent is not None:
                self.svc.say(f"vision lost: none fused for {silent:.0f} s", M.MAV_SEVERITY_WARNING)

    def on_status(self, st: AidStatus) -> None:
        if st.source == "vision" and "inliers" in st.extra:
            self._latest["CMP_VISINL"] = (st.time_s, st.extra["inliers"])
        name = _NIS_NAME.get(st.source)
        if name is not None and math.isfinite(st.nis):
            self._latest[name] = (st.time_s, st.nis)

    def _named_values(self, nav) -> None:
        """Heading σ [deg], and the latest vision inliers, vision NIS and GPS position NIS while recent."""
        f = nav.filter
        if f is None or f.time_s == self._nval_t:  # nothing new (the autopilot is silent)
            return
        self._nval_t = f.time_s
        t_ms = round(f.time_s * 1e3) & 0xFFFFFFFF
        values = []
        est = nav.estimate()
        if est is not None:
            values.append(("CMP_HDGSD", math.degrees(float(est.sd_euler_rad[2]))))
        recent = self.cfg.vision_lost_s
        values += [(k, v) for k, (t, v) in self._latest.items() if 0 <= f.time_s - t <= recent]
        for name, v in values:
            self.svc.send(M.MAVLink_named_value_float_message(t_ms, name.encode(), float(v)))
