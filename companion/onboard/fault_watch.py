"""Fault flags of ``companion run`` that the per-sample path does not raise itself.

:class:`FaultWatch` runs from the service's periodic loop (about 20 Hz of wall time, never per IMU sample): it
compares counters and the latest aid-source records with what it saw last time and announces, once per episode,
what would otherwise only show in the health counters. Windows are in sensor time, so the flags behave alike at
any simulation speed-up; only the IMU stall (the link went quiet) is on the host clock, like ``imu.timeout_s``.

Flags (STATUSTEXT, after ``companion: ``), and the counter each one bumps:

- ``IMU at N Hz, below M Hz`` / ``IMU rate back to N Hz``: accepted IMU samples over ≥ 2 s of sensor time below
  (back above) ``imu.min_rate_hz``; ``imu.rate_low``.
- ``IMU: N duplicate samples dropped``, ``IMU: N out-of-order samples dropped``, ``GPS: N duplicate fixes
  dropped``: duplicated or reordered messages, at most every 5 s each (the navigator counts them:
  ``imu.duplicate``, ``imu.out_of_order``, ``gps.duplicate``).
- ``IMU: N samples stamped off the stream dropped``, ``IMU: N spikes dropped``: isolated samples the following
  ones contradicted (the navigator's ``imu.time_outlier``, ``imu.spike``; see ``companion/nav/imu_guard.py``).
- ``GPS position rejected (test ratio R)``, ``GPS velocity rejected ...``: a fix failed the χ² gate, at most
  every 5 s (navigator ``gps_pos.gated``, ``gps_vel.gated``).
- ``camera tracks silent for 1.0 s``: no track message for ``TRACK_GAP_S`` of sensor time (the service announces
  the resumption itself); ``tracks.silent``.
- ``camera: too few tracks for 1.0 s`` / ``camera tracks back``: every vision record ``too_few_tracks`` for 1 s
  (blackout, lens covered); ``vision.blind``.
- ``no IMU for N s: autopilot off?`` / ``IMU back after N s``: no IMU sample for ``imu.timeout_s`` of host time
  (a battery swap on the autopilot, a cable out), once per episode; ``imu.stalled``. The service stays up and
  keeps its systemd watchdog fed meanwhile: STATUS= and health (``imu_silent_s``) say the same.

After an autopilot reboot (the navigator's ``imu.time_backward``) the streams are requested again at once: an
ArduPilot that rebooted has forgotten SET_MESSAGE_INTERVAL.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

from companion.onboard.health import IMU_REJECTED, Nav, Severity, Svc

RATE_WINDOW_S = 2.0  # IMU rate over at least this much sensor time
REPEAT_S = 5.0  # the same counter-driven flag at most this often [s of sensor time]
BLIND_S = 1.0  # vision records all too_few_tracks this long: the camera sees nothing

_WARN, _NOTICE = Severity.WARNING, Severity.NOTICE
# Navigator counters flagged when they grow (at most every REPEAT_S), and the text (n: the increase since).
COUNTED = (
    (Nav.IMU_DUPLICATE, "IMU: {n} duplicate samples dropped"),
    (Nav.IMU_OUT_OF_ORDER, "IMU: {n} out-of-order samples dropped"),
    (Nav.IMU_TIME_OUTLIER, "IMU: {n} samples stamped off the stream dropped"),
    (Nav.IMU_SPIKE, "IMU: {n} spikes dropped"),
    (Nav.GPS_DUPLICATE, "GPS: {n} duplicate fixes dropped"),
    (Nav.GPS_POS_GATED, "GPS position rejected{ratio}"),
    (Nav.GPS_VEL_GATED, "GPS velocity rejected{ratio}"),
)


class FaultWatch:
    """Call :meth:`tick` from the service loop; it says what it finds through ``say(text, severity)`` (the
    service's :class:`~companion.onboard.status.StatusText`) and reads the service's public state (navigator, counters,
    ``last_imu_host``, ``last_track_t``, ``imu_silent_s``)."""

    def __init__(self, svc, say: Callable[[str, int], None]) -> None:
        self.svc = svc
        self.say = say
        self._rate: deque[tuple[float, int]] = deque(maxlen=512)  # (sensor time, accepted IMU samples)
        self._rate_low = False
        self._seen: dict[str, int] = {}  # counter values at the last flag
        self._next: dict[str, float] = {}  # sensor time before which a flag is not repeated
        self._backward = self._gap = 0
        self._tracks_t: float | None = None  # last track time the silence flag was armed for
        self._silent_flagged = False
        self._blind_since: float | None = None
        self._blind = False
        self._stalled_since: float | None = None  # host time of the last IMU sample before a stall

    def tick(self, now: float) -> None:
        svc = self.svc
        nav = svc.nav
        self._stall(now)
        nc = nav.counters
        if nc[Nav.IMU_TIME_BACKWARD] != self._backward:  # a reboot: the autopilot forgot our stream requests
            self._backward = nc[Nav.IMU_TIME_BACKWARD]
            self._rate.clear()
            svc.request_streams()
        f = nav.filter
        if f is None:
            return
        t = f.time_s
        self._imu_rate(t, nc)
        for key, text in COUNTED:
            self._counted(t, key, text)
        if nav.cfg.vision.enabled:
            self._tracks(t)
            self._vision(t)

    # -- flags ------------------------------------------------------------------------------------------------
    def _say(self, text: str, severity: int = _WARN) -> None:
        self.say(text, severity)

    def _stall(self, now: float) -> None:
        svc = self.svc
        silent = svc.imu_silent_s(now)
        if silent is not None and self._stalled_since is None:
            self._stalled_since = now - silent
            svc.counters[Svc.IMU_STALLED] += 1
            self._say(f"no IMU for {silent:.1f} s: autopilot off?")
        elif silent is None and self._stalled_since is not None and math.isfinite(now - svc.last_imu_host):
            self._say(f"IMU back after {svc.last_imu_host - self._stalled_since:.0f} s", _NOTICE)
            self._stalled_since = None

    def _imu_rate(self, t: float, nc) -> None:
        n = nc[Nav.IMU_RECEIVED] - sum(nc[k] for k in IMU_REJECTED)
        if nc[Nav.IMU_GAP] != self._gap:  # a gap is flagged by the navigator; it is not a low rate
            self._gap = nc[Nav.IMU_GAP]
            self._rate.clear()
        if self._rate and t < self._rate[-1][0]:
            self._rate.clear()
        if not self._rate or t > self._rate[-1][0]:
            self._rate.append((t, n))
        old = next((e for e in reversed(self._rate) if t - e[0] >= RATE_WINDOW_S), None)
        if old is None:
            return
        while self._rate and self._rate[0] is not old:
            self._rate.popleft()
        rate = (n - old[1]) / (t - old[0])
        lo = self.svc.cfg.imu.min_rate_hz
        if rate < lo and not self._rate_low:
            self._rate_low = True
            self.svc.counters[Svc.IMU_RATE_LOW] += 1
            self._say(f"IMU at {rate:.1f} Hz, below {lo:g} Hz")
        elif rate >= lo and self._rate_low:
            self._rate_low = False
            self._say(f"IMU rate back to {rate:.1f} Hz", _NOTICE)

    def _counted(self, t: float, key: str, text: str) -> None:
        total = self.svc.nav.counters[key]
        seen = self._seen.setdefault(key, 0)
        if total > seen and t >= self._next.get(key, -math.inf):
            self._seen[key] = total
            self._next[key] = t + REPEAT_S
            src = key.split(".")[0]
            st = self.svc.nav.last_status.get(src)
            ratio = f" (test ratio {st.test_ratio:.1f})" if st is not None and st.test_ratio == st.test_ratio else ""
            self._say(text.format(n=total - seen, ratio=ratio))

    def _tracks(self, t: float) -> None:
        last = self.svc.last_track_t
        if last is None:
            return
        if last != self._tracks_t:
            self._tracks_t, self._silent_flagged = last, False
        gap = self.svc.TRACK_GAP_S
        if not self._silent_flagged and t - last > gap:
            self._silent_flagged = True
            self.svc.counters[Svc.TRACKS_SILENT] += 1
            self._say(f"camera tracks silent for {gap:.1f} s")

    def _vision(self, t: float) -> None:
        st = self.svc.nav.last_status.get("vision")
        if st is None:
            return
        if st.reason in ("stale", "future"):
            return  # late or early frames say nothing about what the camera sees
        if st.reason != "too_few_tracks":
            self._blind_since = None
            if self._blind:
                self._blind = False
                self._say("camera tracks back", _NOTICE)
            return
        if self._blind_since is None:
            self._blind_since = st.time_s
        if not self._blind and st.time_s - self._blind_since >= BLIND_S:
            self._blind = True
            self.svc.counters[Svc.VISION_BLIND] += 1
            self._say(f"camera: too few tracks for {BLIND_S:.1f} s")
