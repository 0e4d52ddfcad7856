"""The navigation pipeline as one pure object: time checks, initialization, filter, aid sources, estimates.

Live service, replay and simulation all feed it the same typed samples in arrival order, so a recorded flight
replays to the same numbers. Bad input is counted and dropped, never raised: see :attr:`Navigator.counters`.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import Counter, deque
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from . import earth
from . import state as st
from .config import FilterConfig
from .estimate import Estimate, estimate_of
from .filter import ErrorStateFilter, initial_covariance
from .gps import gps_position, gps_velocity
from .imu_guard import ImuGuard
from .rotation import dcm_to_euler, euler_to_dcm
from .types import (
    AidStatus,
    EventLevel,
    GpsFix,
    HeadingSource,
    HeadingState,
    ImuSample,
    NavEvent,
    NavState,
    TrackFrame,
)
from .vision_control import VisionAid
from .yaw_gsf import YawGsf

Array = NDArray[np.float64]


class Navigator:
    """Feeds the :class:`ErrorStateFilter` from a stream of samples and keeps per-input counters."""

    MAX_PENDING = 64
    GPS_LOST_AFTER_S = 3.0
    REBOOT_BACKWARD_S = 1.0  # a backward IMU time step larger than this is an autopilot reboot
    # σ the measured states are released to at a GPS gate timeout, before the fix is fused (far wider than any
    # fix, so the fix sets them): one value for the horizontal axes, one for down.
    RELEASE_SD: ClassVar[dict[str, tuple[float, float]]] = {"gps_pos": (1000.0, 1000.0), "gps_vel": (100.0, 100.0)}
    LEVEL_SAMPLES = 25  # IMU samples averaged for the tilt of a start without the course (0.25 s at 100 Hz)
    MAX_BRIDGED_GAP_S = 60.0  # a forward IMU time step larger than this resets the filter instead of integrating

    def __init__(self, cfg: FilterConfig | None = None, initial: NavState | None = None, P0: Array | None = None):
        self.cfg = cfg or FilterConfig()
        self.counters: Counter[str] = Counter()
        self.statuses: deque[AidStatus] = deque(maxlen=1024)
        self.events: deque[NavEvent] = deque(maxlen=256)  # state changes worth a STATUSTEXT
        self.reset_counter = 0
        self.filter: ErrorStateFilter | None = None
        self.vision = VisionAid(self.cfg.vision)
        self._pending: list[tuple[float, int, object]] = []
        self._seq = 0
        self._last_imu_t: float | None = None
        self._accel_hist: deque[Array] = deque(maxlen=50)
        self._gps_rejected_since: dict[str, float] = {}
        self.last_status: dict[str, AidStatus] = {}  # latest record per aid source (health reporting)
        self._last_gps_fused_t: float | None = None
        self._last_gps_t: float | None = None  # time of the last fix taken: a second one then is a duplicate
        self._gps_lost = False
        self._bias_prior: tuple[Array, Array, Array, Array] | None = None
        self.gsf = YawGsf(self.cfg.heading.gsf)
        # A given initial state (experiment, tests) brings its heading: from_course stands for "given".
        self._heading: tuple[HeadingSource, float] = ("from_course", 0.0)  # source, time of the last change
        self._unknown_fix: tuple[float, float, float] | None = None  # (t, v_N, v_E) of the last fix, heading unknown
        if initial is not None:
            self.filter = ErrorStateFilter(self.cfg, initial.copy(), P0)
            self._last_imu_t = initial.time_s
        self.imu_guard = ImuGuard(self.counters, self.REBOOT_BACKWARD_S, self.cfg.max_imu_gap_s, self._last_imu_t)

    @property
    def initialized(self) -> bool:
        return self.filter is not None

    # -- inputs ----------------------------------------------------------------------------------------
    def imu(self, s: ImuSample) -> bool:
        """Take one IMU interval; returns True when the filter advanced to ``s.time_s``.

        Samples pass :class:`ImuGuard` first: a suspect one waits for a few samples of look-ahead (then False),
        and is dropped when the ones after it contradict it, or released with them when they confirm it."""
        c = self.counters
        c["imu.received"] += 1
        dth, dv = s.dtheta_b_rad.tolist(), s.dvel_b_mps.tolist()  # builtin sums: a third of numpy's cost here
        # A sum is finite only if every element is (inf − inf is NaN): one check instead of six.
        if not (math.isfinite(s.time_s) and math.isfinite(s.dt_s) and s.dt_s > 0.0) or not math.isfinite(
            sum(dth) + sum(dv)
        ):
            c["imu.malformed"] += 1
            return False
        released = self.imu_guard.push(s, dth, dv)
        if len(released) == 1:
            return self._integrate(released[0])
        advanced = False
        for x in released:
            advanced = self._integrate(x)
        return advanced

    def _integrate(self, s: ImuSample) -> bool:
        """Time checks (repeat, out of order, reboot, gap) and one filter step; True when it advanced."""
        c = self.counters
        last = self._last_imu_t
        if last is not None:
            step = s.time_s - last
            if step == 0.0:
                c["imu.duplicate"] += 1
                return False
            if step < 0.0:
                if -step > self.REBOOT_BACKWARD_S:
                    c["imu.time_backward"] += 1
                    self.reset(f"IMU time jumped back {-step:.1f} s (autopilot reboot?)")
                    self._last_imu_t = s.time_s
                else:
                    c["imu.out_of_order"] += 1
                return False
            if step > self.cfg.max_imu_gap_s:
                c["imu.gap"] += 1
                if self.filter is None:
                    self._accel_hist.clear()  # the motion before the gap is not the one to level on
                else:
                    if step > self.MAX_BRIDGED_GAP_S:
                        # One sample scaled over the whole gap is no dead reckoning: the state becomes garbage that
                        # is still finite (beyond float32 after ~10 days). Start again from GPS, as after a reboot.
                        c["imu.time_forward"] += 1
                        self.reset(f"IMU time jumped ahead {step:.0f} s")
                        self._last_imu_t = s.time_s
                        return False
                    self.events.append(NavEvent(f"IMU gap {step:.2f} s", EventLevel.WARNING))
                    self.filter.ins.reset_history()
                    self.filter.bridge_gap(step, s.dt_s)  # the held sample's noise acts for the whole gap
            if abs(step - s.dt_s) > 1e-6:
                # The interval the filter integrates is the one between timestamps; scale the increments.
                k = step / s.dt_s
                s = ImuSample(s.time_s, step, s.dtheta_b_rad * k, s.dvel_b_mps * k, True)
        self._last_imu_t = s.time_s
        f = self.filter
        if f is None:
            self._accel_hist.append(s.dvel_b_mps / s.dt_s)  # for levelling at initialization
            self._drain(s.time_s)
            return False
        f.propagate(s)
        if self._heading[0] in ("unknown", "from_prior") and self.gsf.started:
            self._gsf_imu(f, s.dt_s)
        self._check_gps_timeout(s.time_s)
        if not f.healthy():
            c["filter.diverged"] += 1
            self.reset("filter diverged", EventLevel.ERROR)
            return False
        self._drain(s.time_s)
        return True

    def gps(self, fix: GpsFix) -> None:
        c = self.counters
        c["gps.received"] += 1
        vals = (fix.time_s, fix.lat_rad, fix.lon_rad, fix.alt_m)
        vn, ve = float(fix.vel_n_mps[0]), float(fix.vel_n_mps[1])
        # No horizontal velocity (both NaN: GPS_RAW_INT's "unknown") still gives a position; half of one is corrupt.
        no_vel = math.isnan(vn) and math.isnan(ve)
        if (
            not all(math.isfinite(v) for v in vals)
            or abs(fix.lat_rad) > math.pi / 2
            or not (no_vel or (math.isfinite(vn) and math.isfinite(ve)))
        ):
            c["gps.malformed"] += 1
            return
        if fix.fix_type < 3:
            c["gps.no_3d_fix"] += 1
            return
        if fix.time_s == self._last_gps_t:  # the same fix again (a duplicated message): fusing it twice is
            c["gps.duplicate"] += 1  # double-counting its information
            return
        self._last_gps_t = fix.time_s
        if no_vel:
            c["gps.no_velocity"] += 1  # position fused alone
        self._queue(fix.time_s, fix)

    def frame(self, fr: TrackFrame) -> None:
        c = self.counters
        c["frame.received"] += 1
        if not self.cfg.vision.enabled:
            c["frame.ignored"] += 1
            return
        if (
            not math.isfinite(fr.time_s)
            or fr.uv.ndim != 2
            or fr.uv.shape != (len(fr.ids), 2)
            or not np.all(np.isfinite(fr.uv))
            or not (math.isfinite(fr.sigma_norm) and fr.sigma_norm > 0)
            or len(np.unique(fr.ids)) != len(fr.ids)
        ):
            c["frame.malformed"] += 1
            return
        self._queue(fr.time_s, fr)

    # -- internals -------------------------------------------------------------------------------------
    def _queue(self, t: float, item: object) -> None:
        last = self._last_imu_t
        if last is not None and t <= last:
            self._apply(item)
            return
        if len(self._pending) >= self.MAX_PENDING:
            # Keep what is due soonest; the furthest-future item is the likeliest garbage.
            self._pending.pop()
            self.counters["pending.overflow"] += 1
        self._seq += 1
        bisect.insort(self._pending, (t, self._seq, item), key=lambda e: (e[0], e[1]))

    def _drain(self, t_now: float) -> None:
        while self._pending and self._pending[0][0] <= t_now:
            self._apply(self._pending.pop(0)[2])

    def _apply(self, item: object) -> None:
        if isinstance(item, GpsFix):
            self._apply_gps(item)
        elif isinstance(item, TrackFrame):
            self._apply_frame(item)

    def _apply_gps(self, fix: GpsFix) -> None:
        c = self.counters
        f = self.filter
        # Before the filter exists its time is the IMU's: a fix held while the IMU was silent (a start in flight
        # on frames held while the core loaded) is as stale to start from as to fuse: its position, velocity
        # and course are where the vehicle was.
        t_ref = f.time_s if f is not None else self._last_imu_t
        dt_back = 0.0 if t_ref is None else t_ref - fix.time_s
        if f is None and dt_back <= self.cfg.gps.max_delay_s:
            if math.isnan(fix.vel_n_mps[0]):  # the velocity is needed for the state (and the yaw estimator)
                c["gps.waiting_for_velocity"] += 1
                return
            if self.cfg.init.wait_for_course and not self._course_usable(fix):
                c["gps.waiting_for_motion"] += 1
                return
            if not self._course_usable(fix) and len(self._accel_hist) < self.LEVEL_SAMPLES:
                c["gps.waiting_for_levelling"] += 1  # tilt only: the tilt is all it has, so level on enough IMU
                return
            self._initialize(fix)
            return
        if dt_back > self.cfg.gps.max_delay_s:
            c["gps.stale"] += 1
            # One record per source the fix would have fed, as for a fused one.
            self._record(AidStatus("gps_pos", fix.time_s, False, "stale"))
            if not math.isnan(fix.vel_n_mps[0]):
                self._record(AidStatus("gps_vel", fix.time_s, False, "stale"))
            return
        dt_back = max(dt_back, 0.0)
        if self._heading[0] == "unknown":
            # Tilt only: the heading stays uncorrelated at its placeholder σ, so no fix turns it on a model
            # linearized about a heading that may be wrong by anything (K's heading row is then zero). The
            # horizontal velocity change since the last fix was integrated along that heading: turned by any angle
            # it is off by up to 2|Δv| in any direction, which the linear model (one direction) does not hold. |Δv|
            # is the receiver's, beyond its noise: the INS's own would hold the tilt error it is to measure.
            var = var_r = 0.0
            prev, vn, ve = self._unknown_fix, float(fix.vel_n_mps[0]), float(fix.vel_n_mps[1])
            if not math.isnan(vn):
                if prev is not None:
                    s_v = max(fix.vel_acc_mps or self.cfg.gps.sigma_vel_mps, self.cfg.gps.min_sigma_vel_mps)
                    var = 4.0 * max(0.0, (vn - prev[1]) ** 2 + (ve - prev[2]) ** 2 - 4.0 * s_v * s_v)
                    var_r = var * (fix.time_s - prev[0]) ** 2 / 3.0
                self._unknown_fix = (fix.time_s, vn, ve)
            sd_unknown = self.cfg.heading.unknown_sd_rad
            # The keyframe clone's heading too: the vision pair's rotation between the frames is read from it.
            f.forget([st.HEADING] if f.clone_nav is None else [st.HEADING, st.CATT.start + 2], sd_unknown)
            if var > 0.0:  # and the position by the integral of that velocity error
                f.inflate([st.POS.start, st.POS.start + 1, st.VEL.start, st.VEL.start + 1], [var_r, var_r, var, var])
        # Each measurement is built just before it is fused: the position update corrects the state first.
        builders = [lambda: gps_position(f.nav, fix, self.cfg.gps, dt_back)]
        if not math.isnan(fix.vel_n_mps[0]):  # a fix without velocity (see gps()) gives its position only
            builders.append(
                lambda: gps_velocity(f.nav, fix, self.cfg.gps, dt_back, f.last_omega_ib_b_rps, f.accel_n_mps2())
            )
        for build in builders:
            meas = build()
            # After a gate timeout the filter, not the receiver, is the likely culprit (as EKF2 decides).
            first_reject = self._gps_rejected_since.get(meas.source)
            timed_out = first_reject is not None and fix.time_s - first_reject > self.cfg.gps.gate_timeout_s
            status = f.fuse(meas, self.cfg.gps.gate_prob)
            if timed_out and not status.fused:
                # EKF2's answer: reset the measured states to the receiver (their covariance forgotten, their
                # correlations dropped) rather than force the fix through a covariance that locked it out.
                sd_ne, sd_d = self.RELEASE_SD[meas.source]
                f.forget(st.POS if meas.source == "gps_pos" else st.VEL, [sd_ne, sd_ne, sd_d])
                status = f.fuse(meas, self.cfg.gps.gate_prob)  # same innovation and H: only P changed
                if status.fused:
                    status = dataclasses.replace(status, reason="fused_reset")
                    self.events.append(NavEvent(f"{meas.source}: gate timeout, reset to the fix", EventLevel.WARNING))
            if status.fused:
                self._gps_rejected_since.pop(meas.source, None)
            elif first_reject is None:
                self._gps_rejected_since[meas.source] = fix.time_s
            if status.fused and meas.source == "gps_pos":
                self._last_gps_fused_t = fix.time_s
                if self._gps_lost:
                    self._gps_lost = False
                    self.events.append(NavEvent("GPS regained", EventLevel.NOTICE))
            self._record(status)
            c[f"{meas.source}.{status.reason}"] += 1
        if self._heading[0] in ("unknown", "from_prior") and self.gsf.started and not math.isnan(fix.vel_n_mps[0]):
            self._gsf_fix(fix)

    def _gsf_imu(self, f: ErrorStateFilter, dt: float) -> None:
        """The last IMU interval to the yaw estimator: Δv levelled (its n-frame horizontal part turned back by the
        nominal yaw, which cancels: only roll and pitch act) and the rotation about down, (C Δθ)_D."""
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = f.nav.C_b_n.tolist()
        v0, v1, v2 = f.ins.dvel_c
        dn, de = c00 * v0 + c01 * v1 + c02 * v2, c10 * v0 + c11 * v1 + c12 * v2
        t0, t1, t2 = f.ins.dtheta_c
        h = math.hypot(c00, c10)
        cy, sy = (c00 / h, c10 / h) if h > 1e-9 else (1.0, 0.0)
        self.gsf.imu(cy * dn + sy * de, -sy * dn + cy * de, c20 * t0 + c21 * t1 + c22 * t2, dt)

    def _gsf_fix(self, fix: GpsFix) -> None:
        g = self.cfg.gps
        self.gsf.gps_velocity(fix.vel_n_mps[:2], max(fix.vel_acc_mps or g.sigma_vel_mps, g.min_sigma_vel_mps))
        gsf, prior = self.gsf, self._heading[0] == "from_prior"
        if gsf.sd_rad < self.cfg.heading.gsf.accept_sd_rad and not (prior and gsf.sd_rad >= self.heading.sd_rad):
            self._set_heading(gsf.yaw_rad, gsf.sd_rad, "from_gsf")

    def yaw_prior(self, time_s: float, yaw_rad: float) -> None:
        """The autopilot's own yaw (ATTITUDE: its compass), taken as the heading with σ heading.prior_sd_rad while
        the heading is unknown and heading.from_prior is on. Its time is not checked against the filter's: a
        prior's σ (15°) is far beyond the yaw change of one message's delay."""
        c = self.counters
        if not self.cfg.heading.from_prior or self.filter is None or self._heading[0] != "unknown":
            return
        if not (math.isfinite(time_s) and math.isfinite(yaw_rad)):
            c["heading.prior_malformed"] += 1
            return
        self._set_heading(yaw_rad, self.cfg.heading.prior_sd_rad, "from_prior")

    def _set_heading(self, yaw_rad: float, sd_rad: float, source: HeadingSource) -> None:
        """Turn the solution to ``yaw_rad`` (ZYX yaw) with 1σ ``sd_rad`` and announce where it came from. A
        vision keyframe pair in progress was predicted with the old heading: it is dropped."""
        f = self.filter
        assert f is not None
        yaw_now = dcm_to_euler(f.nav.C_b_n)[2]
        dpsi = (yaw_rad - yaw_now + math.pi) % (2.0 * math.pi) - math.pi
        f.drop_clone()
        self.vision.reset()
        f.reset_heading(dpsi, sd_rad)
        was = self._heading
        self._heading = (source, f.time_s)
        self.counters[f"heading.{source}"] += 1
        self.events.append(NavEvent(
            f"heading {source.replace('_', ' ')}: {math.degrees(yaw_rad) % 360.0:.1f}° ± {math.degrees(sd_rad):.1f}°"
            + (f", {f.time_s - was[1]:.1f} s after the first fix" if was[0] == "unknown" else "")
        ))

    @property
    def heading(self) -> HeadingState:
        """The heading's source and 1σ (σ of φ_D; the placeholder σ while unknown), for health and outputs."""
        f = self.filter
        src, since = self._heading
        if f is None:
            return HeadingState("unknown", math.inf, since)
        return HeadingState(src, math.sqrt(float(f.P[st.HEADING, st.HEADING])), since)

    def _apply_frame(self, fr: TrackFrame) -> None:
        f = self.filter
        if f is None:
            self.counters["frame.before_init"] += 1
            return
        status = self.vision.take(f, fr, self._heading[0] == "unknown", self.cfg.heading, self.cfg.init.yaw_rad)
        if status.reason == "heading_aligned":
            yaw, sd = status.extra["heading_rad"], status.extra["heading_sd_rad"]
            self._set_heading(yaw, max(sd, self.cfg.heading.vision_min_sd_rad), "from_vision")
        self._record(status)
        self.counters[f"vision.{status.reason}"] += 1
        if status.extra.get("heading_reset"):
            self.counters["vision.heading_reset"] += 1
            self.events.append(NavEvent("vision: gate timeout, heading uncertainty reset", EventLevel.WARNING))

    def _record(self, status: AidStatus) -> None:
        self.statuses.append(status)
        self.last_status[status.source] = status

    def _check_gps_timeout(self, t: float) -> None:
        last = self._last_gps_fused_t
        if not self._gps_lost and last is not None and t - last > self.GPS_LOST_AFTER_S:
            self._gps_lost = True
            self.counters["gps.lost"] += 1
            self.events.append(NavEvent(f"GPS lost (no fix fused for {t - last:.0f} s)", EventLevel.WARNING))

    def _course_usable(self, fix: GpsFix) -> bool:
        """The course gives the heading above the configured speed (fixed-wing: the nose along the velocity)."""
        cfg = self.cfg
        speed = math.hypot(fix.vel_n_mps[0], fix.vel_n_mps[1])
        return cfg.heading.from_course and cfg.init.min_speed_mps > 0.0 and speed > cfg.init.min_speed_mps

    def _initialize(self, fix: GpsFix) -> None:
        """Start from a GPS fix: roll/pitch from the mean specific force; the yaw from the course over ground when
        heading.from_course is on and the fix is faster than init.min_speed_mps, else unknown (tilt only) until a
        heading source gives it (see _set_heading)."""
        cfg = self.cfg
        if self._accel_hist:
            f_b = np.mean(np.array(self._accel_hist), axis=0)
            roll = math.atan2(-f_b[1], -f_b[2])
            pitch = math.atan2(f_b[0], math.hypot(f_b[1], f_b[2]))
        else:
            roll = pitch = 0.0
        v = np.array(fix.vel_n_mps, float)
        if not np.isfinite(v[2]):
            v[2] = 0.0
        from_course = self._course_usable(fix)
        yaw = math.atan2(v[1], v[0]) if from_course else 0.0
        C = euler_to_dcm(roll, pitch, yaw)
        lever_n = C @ np.asarray(cfg.gps.lever_arm_b_m, float)
        lat, lon, alt = earth.displace(fix.lat_rad, fix.lon_rad, fix.alt_m, -lever_n)
        t0 = self._last_imu_t if self._last_imu_t is not None else fix.time_s
        nav = NavState(t0, lat, lon, alt, v, C)
        P0 = initial_covariance(cfg)
        if not from_course and len(self._accel_hist) >= self.LEVEL_SAMPLES:
            # Slower than forward flight: the mean specific force is gravity (a hover holding against wind is
            # tilted, not accelerating), so the levelled tilt is good to the accelerometer bias and the motion.
            tilt = slice(st.ATT.start, st.ATT.start + 2)
            P0[tilt, tilt] = np.eye(2) * cfg.init.levelled_roll_pitch_rad**2
        g, k = cfg.gps, cfg.init.from_fix_sigma_scale
        s_ne = k * (fix.h_acc_m or g.sigma_pos_ne_m)
        s_d = k * (fix.v_acc_m or g.sigma_pos_d_m)
        s_v = k * (fix.vel_acc_mps or g.sigma_vel_mps)
        s_vd = s_v if fix.has_vel_d else cfg.init.vel_d_unmeasured_mps
        P0[st.POS, st.POS] = np.diag([s_ne**2, s_ne**2, s_d**2])
        P0[st.VEL, st.VEL] = np.diag([s_v**2, s_v**2, s_vd**2])
        if not from_course:
            P0[st.HEADING, st.HEADING] = cfg.heading.unknown_sd_rad**2  # until a heading source gives it
        if self._bias_prior is not None:
            nav.bias_gyro_rps, nav.bias_accel_mps2, P0[st.BG, st.BG], P0[st.BA, st.BA] = (
                x.copy() for x in self._bias_prior
            )
        self.filter = ErrorStateFilter(cfg, nav, P0)
        self.vision.reset()
        self._last_gps_fused_t = fix.time_s
        self._gps_lost = False
        self.counters["filter.initialized"] += 1
        self._heading = ("from_course" if from_course else "unknown", nav.time_s)
        self._unknown_fix = None
        self.gsf.reset()
        if not from_course and cfg.heading.gsf.enabled:
            self.gsf.gps_velocity(v[:2], max(fix.vel_acc_mps or g.sigma_vel_mps, g.min_sigma_vel_mps))
        how = "yaw from course" if from_course else "heading unknown: tilt only"
        self.events.append(NavEvent(f"initialized from GPS ({how})", EventLevel.NOTICE))

    def reset(self, reason: str, level: EventLevel = EventLevel.WARNING) -> None:
        """Drop the solution; it re-initializes from the next good GPS fix. Bumps ``reset_counter``.

        The IMU bias estimates and their covariance survive: they belong to the sensor, not to the autopilot's
        boot, and they make the re-initialized attitude converge in seconds instead of tens of seconds."""
        f = self.filter
        if f is not None and f.healthy():
            P = f.P
            self._bias_prior = (
                f.nav.bias_gyro_rps.copy(),
                f.nav.bias_accel_mps2.copy(),
                P[st.BG, st.BG].copy(),
                P[st.BA, st.BA].copy(),
            )
        self.filter = None
        self.vision.reset()
        self.gsf.reset()
        self._gps_rejected_since.clear()
        self._last_gps_t = None
        self._pending.clear()
        self._accel_hist.clear()
        self.reset_counter += 1
        self.counters["filter.reset"] += 1
        self.events.append(NavEvent("reset: " + reason, level))

    # -- outputs ---------------------------------------------------------------------------------------
    def attitude(self) -> tuple[tuple[float, float, float], Array] | None:
        """(roll, pitch, yaw) and the bias-corrected body rate: the cheap part of :meth:`estimate` (ATTITUDE)."""
        f = self.filter
        if f is None:
            return None
        return dcm_to_euler(f.nav.C_b_n), f.last_omega_ib_b_rps

    def estimate(self) -> Estimate | None:
        f = self.filter
        return None if f is None else estimate_of(f, self.reset_counter, self._heading[0] != "unknown")

    def pop_statuses(self) -> list[AidStatus]:
        out = list(self.statuses)
        self.statuses.clear()
        return out
