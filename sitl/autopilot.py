"""The mock autopilot: streams a simulated flight over MAVLink 2 as ArduPilot would, answers the few commands a
companion sends, injects link faults, and scores the estimates that come back against truth."""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from companion.nav.rotation import quat_to_dcm
from companion.nav.types import GpsFix, ImuSample

from . import geo
from . import mavlink_io as mio
from . import score as sc
from .autopilot_score import ESTIMATES, score_flight
from .faults import GPS_JUMP_M, IMU_RATE_FAULT_HZ, Fault, FaultState
from .mavlink_io import mavlink
from .scenarios import Scenario, sensor_streams
from .trajectory import MultirotorTrajectory

if TYPE_CHECKING:
    from .camera_stream import CameraStream
    from .trajectory import Truth

IMU_MSGS = {"raw": "RAW_IMU", "scaled": "SCALED_IMU", "highres": "HIGHRES_IMU"}
SHORT = {"ATTITUDE": "ATT", "VISION_POSITION_ESTIMATE": "VPE", "VISION_SPEED_ESTIMATE": "VSE", "ODOMETRY": "ODO"}
DEFAULT_IMU_HZ = 50.0  # ArduPilot's default stream rate for the IMU group
TELEMETRY_S = {"HEARTBEAT": 1.0, "SYSTEM_TIME": 1.0, "ATTITUDE": 0.1, "SIMSTATE": 0.1}
_TICK_US = 200_000  # cadence of garbage and crc frames
_STREAM_ATT, _STREAM_FAULT = 10, 20  # SeedSequence indices, clear of the scenario's sensors (0–3)
_ATT_ERR_RAD, _ATT_ERR_TAU_S = math.radians(1.0), 30.0
_SENT_KEEP = 4096  # IMU send times kept for latency matching



class MockAutopilot:
    """Streams ``scenario`` on a pymavlink link in lockstep with sim time, paced at ``speedup`` × wall clock.

    ``run()`` streams to the end of the flight or until ``stop()`` (safe from a signal handler) and returns
    :meth:`score`. Everything sent is a function of the seed and of the commands received.
    """

    drain_s = 0.3  # wall time to keep receiving after the last epoch

    def __init__(
        self,
        conn: mio.Link,
        scenario: Scenario,
        seed: int,
        *,
        speedup: float = 1.0,
        imu_msg: str = "raw",
        autopilot: str = "ardupilot",
        faults: Sequence[Fault] = (),
        score_after_s: float = 20.0,
        wait_for_peer: bool = False,
        out: TextIO | None = None,
        camera: Callable[[Truth], CameraStream] | None = None,
        reopen: Callable[[], mio.Link] | None = None,
    ) -> None:
        self.conn, self.mav, self.scenario, self.seed = conn, conn.mav, scenario, seed
        self._reopen = reopen  # link_drop: opens the link again (None: the link stays closed)
        self.w, self.pacer, self.out = mio.Writer(conn), mio.Pacer(speedup), out or sys.stdout
        self.imu_msg, self.imu_name = imu_msg, IMU_MSGS[imu_msg]
        self.autopilot = autopilot  # what the HEARTBEAT announces: "ardupilot" or "px4"
        self.multirotor = isinstance(scenario.trajectory, MultirotorTrajectory)  # HEARTBEAT: a quadrotor
        self.score_after_s, self.wait_for_peer = score_after_s, wait_for_peer
        self.truth, self.imu_sim, self._imu_iter, self._gps = sensor_streams(scenario, seed)
        self.camera = camera(self.truth) if camera is not None else None  # shares our truth: one integration
        self.imu_rate_hz, self.gps_rate_hz = scenario.imu.rate_hz, scenario.gps.rate_hz
        self.imu_k, self.gps_k = self._decimation(DEFAULT_IMU_HZ), 1  # k = 0: stream disabled
        self.periods_s, self._due = dict(TELEMETRY_S), dict.fromkeys(TELEMETRY_S, 0.0)
        traj = scenario.trajectory
        self.start_e7 = mio.origin_e7(traj.lat0_rad, traj.lon0_rad, traj.alt0_m)
        self.origin_e7 = self.start_e7  # scoring origin: the companion's once it sets a different one
        self.faults = [
            FaultState(f, np.random.default_rng(np.random.SeedSequence([seed, _STREAM_FAULT, i])))
            for i, f in enumerate([*(Fault.parse(x) for x in scenario.faults), *faults])  # the flight's own first
        ]
        self._att_rng = np.random.default_rng(np.random.SeedSequence([seed, _STREAM_ATT]))
        self._att_err, self._att_err_t = self._att_rng.normal(0.0, _ATT_ERR_RAD, 3), 0.0
        self.now = 0.0  # sim time of the last epoch
        self.jump_s: float | None = None  # sim time of a reboot (boot time restarts at 0 there)
        self.link_down = False  # link_drop: closed, nothing sent or received
        self._quiet_until = -math.inf  # reboot with a duration: the autopilot sends nothing before this
        self.statustexts: list[dict[str, Any]] = []  # the companion's STATUSTEXT, stamped with sim time
        self._chunks: dict[tuple, tuple[float, list[str]]] = {}  # STATUSTEXT being reassembled: (src, id) → parts
        self.fault_log: list[dict[str, Any]] = []  # what the faults did when (sim time)
        self.error_series: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # set by score(): (t, error) per quantity
        self._stopped, self._imu_j, self._gi = False, 0, 0
        self._acc = np.zeros(7)  # Σdθ (3), Σdv (3), Σdt since the last IMU message
        self._held: tuple[bytes, int] | None = None  # reorder: the first of a pair
        self._sent_keys: list[int] = []  # boot µs of sent IMU messages, sorted
        self._sent_at: dict[int, float] = {}
        self.received: dict[str, int] = {}
        self.rx_times: dict[str, list[float]] = {}
        self.att: list[tuple[float, float, float, float]] = []
        self.pos: list[tuple[float, ...]] = []  # t, x, y, z, origin lat, lon, alt
        self.vel: dict[str, list[tuple[float, float, float, float]]] = {"VSE": [], "ODO": []}
        self.lat_ms: list[float] = []
        self.rx_bad = 0
        self._noted: set[str] = set()
        self.wall0 = time.monotonic()
        self.wall_end: float | None = None
        self._st = (self.wall0, 0.0, 0)  # wall, sim, IMU count at the last status line

    # ---- control --------------------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stopped = True

    def run(self) -> dict[str, Any]:
        if self.wait_for_peer:
            self._say(f"waiting for a peer on {self.conn.address}")
            while not mio.has_peer(self.conn) and not self._stopped:
                self._poll()
                time.sleep(0.02)
        self.pacer.start()
        self.wall0 = time.monotonic()
        self._st = (self.wall0, 0.0, 0)
        for s in self._imu_iter:
            self.pacer.wait(s.time_s, None if self.link_down else self.conn, self._poll, lambda: self._stopped)
            if self._stopped:
                break
            self._epoch(s)
            self._status()
        self._flush_held()
        self.wall_end = time.monotonic()
        end = time.monotonic() + self.drain_s  # answers to the last samples are still on their way
        while time.monotonic() < end and not self._stopped:
            self._poll()
            time.sleep(0.01)
        return self.score()

    # ---- streaming ------------------------------------------------------------------------------------------
    def _decimation(self, hz: float) -> int:
        return max(1, round(self.imu_rate_hz / hz))

    def _boot_us(self, t_s: float) -> int:
        return round(t_s * 1e6) - (0 if self.jump_s is None else round(self.jump_s * 1e6))

    def _active(self, kind: str, t_s: float) -> bool:
        """A fault of this kind is on at t; counts one use of it."""
        for f in self.faults:
            if f.fault.kind == kind and f.fault.active(t_s):
                f.count += 1
                return True
        return False

    def _fault_on(self, kind: str, t_s: float) -> FaultState | None:
        """The first fault of this kind active at t (without counting a use)."""
        return next((f for f in self.faults if f.fault.kind == kind and f.fault.active(t_s)), None)

    def _log(self, f: FaultState, t: float, what: str) -> None:
        self.fault_log.append({"t_s": t, "kind": f.fault.kind, "event": what})
        self._say(f"fault {f.fault.kind}: {what} at sim {t:.3f} s")

    def _fault_edges(self, t: float) -> None:
        """Faults that act at their start and end: reboot, link_drop, zenoh_restart."""
        for f in self.faults:
            kind, flt = f.fault.kind, f.fault
            if kind not in ("reboot", "link_drop", "zenoh_restart"):
                continue
            if not f.started and t >= flt.start_s:
                f.started = True
                if kind == "reboot":
                    self._reboot(f, t)
                elif kind == "link_drop":
                    f.count = 1
                    self.link_down = True
                    self._flush_held()
                    with contextlib.suppress(Exception):
                        self.conn.close()
                    self._log(f, t, f"link {self.conn.address} closed for {flt.duration_s:g} s")
                elif self.camera is not None:
                    f.count = 1
                    self.camera.suspend()
                    self._log(f, t, f"Zenoh session closed for {flt.duration_s:g} s")
            if f.started and not f.ended and t >= flt.end_s:
                if kind == "link_drop":
                    if not self._reconnect(f, t):
                        continue  # tried again at the next epoch
                elif kind == "zenoh_restart" and self.camera is not None:
                    try:
                        self.camera.resume()
                    except Exception as e:  # zenoh.ZError: try again at the next epoch
                        self._note(f"zenoh{t:.0f}", f"Zenoh session not reopened yet: {e}")
                        continue
                    self._log(f, t, "Zenoh session reopened")
                f.ended = True

    def _reboot(self, f: FaultState, t: float) -> None:
        """Boot time and sequence numbers restart; stream rates fall back to their defaults (ArduPilot forgets
        SET_MESSAGE_INTERVAL); with a duration the autopilot is silent that long (boot time runs meanwhile)."""
        f.count, self.jump_s = 1, f.fault.start_s
        self._quiet_until = f.fault.end_s
        self.mav.seq = 0
        self.imu_k, self.gps_k = self._decimation(DEFAULT_IMU_HZ), 1
        self.periods_s, self._due = dict(TELEMETRY_S), dict.fromkeys(TELEMETRY_S, f.fault.end_s)
        self._held, self._acc = None, np.zeros(7)
        self._sent_keys.clear()
        self._sent_at.clear()
        self._log(f, t, "autopilot reboot, boot time restarts at 0" + (
            f", silent for {f.fault.duration_s:g} s" if f.fault.duration_s else ""))  # fmt: skip

    def _reconnect(self, f: FaultState, t: float) -> bool:
        if self._reopen is None:
            return True  # nothing to reopen with: the link stays down
        try:
            conn = self._reopen()
        except mio.LinkError as e:
            self._note(f"reopen{t:.0f}", f"link not reopened yet: {e}")
            return False
        conn.mav.seq = self.mav.seq  # the same autopilot, still counting
        self.conn, self.mav = conn, conn.mav
        self.w.conn, self.w.mav = conn, conn.mav
        self.link_down = False
        self._log(f, t, f"link {conn.address} reopened")
        return True

    def _epoch(self, s: ImuSample) -> None:
        t = self.now = s.time_s
        if self.faults:
            self._fault_edges(t)
        boot_us = self._boot_us(t)
        self._acc += np.concatenate([s.dtheta_b_rad, s.dvel_b_mps, [s.dt_s]])
        self._imu_j += 1
        quiet = self.link_down or t < self._quiet_until  # nothing goes out (the sim flies on)
        k, slow = self.imu_k, None
        if k and (slow := self._fault_on("imu_rate", t)) is not None:
            k = max(k, self._decimation(IMU_RATE_FAULT_HZ))
        if k and self._imu_j % k == 0:
            if quiet or self._active("imu_gap", t):
                self._acc = np.zeros(7)  # messages not sent are lost, not averaged into the next one
            else:
                self._send_imu(t, boot_us)
                if slow is not None:
                    slow.count += 1
        if self.camera is not None:  # lockstep: the frame of epoch t follows the IMU message of t
            dark = self._fault_on("camera_blackout", t)
            self.camera.dark = dark is not None
            n = self.camera.dark_frames
            self.camera.on_epoch(t, self._boot_us)
            if dark is not None:
                dark.count += self.camera.dark_frames - n
        while self._gi < len(self._gps) and self._gps[self._gi][0] <= t + 1e-9:
            if self.gps_k and self._gi % self.gps_k == 0 and not quiet:
                self._send_gps(t, self._gps[self._gi][1])
            self._gi += 1
        due = [n for n, d in self._due.items() if t + 1e-9 >= d]
        if due:
            self._telemetry(t, boot_us, due, quiet)
        self._inject(s, t, boot_us, quiet)

    def _send_imu(self, t: float, boot_us: int) -> None:
        acc, self._acc = self._acc, np.zeros(7)
        gyro, accel = acc[0:3] / acc[6], acc[3:6] / acc[6]  # the mean over the k intervals
        for f in self.faults:
            if f.fault.kind == "absurd_imu" and not f.count and t >= f.fault.start_s:
                f.count = 1
                sign = f.rng.choice([-1.0, 1.0], 6)
                unit_a, unit_g = (1.0, 1.0) if self.imu_msg == "highres" else (mio.G0_MPS2 / 1000.0, 1e-3)
                accel, gyro = 32000.0 * sign[:3] * unit_a, 32000.0 * sign[3:] * unit_g
        buf = self.w.pack(mio.imu_message(self.mav, self.imu_msg, boot_us, accel, gyro))
        if self._active("reorder", t):
            if self._held is None:
                self._held = (buf, boot_us)
                return
            held, self._held = self._held, None
            self._write_imu(buf, boot_us)
            self._write_imu(*held)
            return
        self._flush_held()
        self._write_imu(buf, boot_us, 2 if self._active("duplicate", t) else 1)

    def _write_imu(self, buf: bytes, boot_us: int, copies: int = 1) -> None:
        if self.link_down:
            return
        self.w.write(buf, copies)
        if boot_us not in self._sent_at:
            bisect.insort(self._sent_keys, boot_us)
            self._sent_at[boot_us] = time.monotonic()
            if len(self._sent_keys) > _SENT_KEEP:
                del self._sent_at[self._sent_keys.pop(0)]

    def _flush_held(self) -> None:
        if self._held is not None:
            held, self._held = self._held, None
            self._write_imu(*held)

    def _send_gps(self, t: float, fix: GpsFix) -> None:
        boot_us = self._boot_us(fix.time_s)
        if boot_us < 0:  # valid before a reboot, arriving after it
            return
        nofix = self._active("gps_outage", t)
        jump = None if nofix else self._fault_on("gps_jump", t)
        if jump is not None:  # multipath: the position is off, the receiver does not know (same accuracies)
            jump.count += 1
            if jump.bearing is None:  # one direction for the whole fault
                jump.bearing = float(jump.rng.uniform(0.0, 2.0 * math.pi))
            d = np.array([[GPS_JUMP_M * math.cos(jump.bearing), GPS_JUMP_M * math.sin(jump.bearing), 0.0]])
            lat, lon, _ = geo.displace(np.array([fix.lat_rad]), np.array([fix.lon_rad]), np.array([fix.alt_m]), d)
            fix = dataclasses.replace(fix, lat_rad=float(lat[0]), lon_rad=float(lon[0]))
        msg = mio.gps_nofix(self.mav, boot_us) if nofix else mio.gps_raw_int(self.mav, boot_us, fix)
        self.w.send(msg, 2 if self._active("duplicate", t) else 1)

    def _telemetry(self, t: float, boot_us: int, due: list[str], quiet: bool = False) -> None:
        st = self.truth.state([t]) if {"ATTITUDE", "SIMSTATE"} & set(due) and not quiet else None
        for name in due:
            self._due[name] = math.inf if math.isinf(self.periods_s[name]) else self._due[name] + self.periods_s[name]
            if self._due[name] <= t:  # after a rate change: restart the grid here
                self._due[name] = t + self.periods_s[name]
            if quiet:
                continue
            if name == "HEARTBEAT":
                self.w.send(mio.heartbeat(self.mav, self.autopilot, self.multirotor))
            elif name == "SYSTEM_TIME":
                self.w.send(mio.system_time(self.mav, round(t * 1e6), boot_us))
            elif name == "ATTITUDE" and st is not None:
                a = math.exp(-(t - self._att_err_t) / _ATT_ERR_TAU_S)  # Gauss–Markov: the EKF's slow wander
                self._att_err = a * self._att_err + math.sqrt(1.0 - a * a) * self._att_rng.normal(0.0, _ATT_ERR_RAD, 3)
                self._att_err_t = t
                eul = st.euler_rad[0] + self._att_err
                eul[2] = (eul[2] + math.pi) % (2.0 * math.pi) - math.pi
                self.w.send(mio.attitude(self.mav, boot_us, eul, st.omega_ib_b_rps[0]))
            elif name == "SIMSTATE" and st is not None:
                msg = mio.simstate(
                    self.mav, st.euler_rad[0], st.f_b_mps2[0], st.omega_ib_b_rps[0], st.lat_rad[0], st.lon_rad[0]
                )
                self.w.send(msg)

    def _inject(self, s: ImuSample, t: float, boot_us: int, quiet: bool = False) -> None:
        t_us = round(t * 1e6)
        for f in self.faults:
            if f.fault.kind not in ("garbage", "crc"):
                continue
            while f.tick_us <= t_us and f.tick_us < f.end_us:
                f.tick_us += _TICK_US
                if quiet:
                    continue
                f.count += 1
                if f.fault.kind == "garbage":
                    self.w.write(f.rng.integers(0, 256, int(f.rng.integers(8, 64)), dtype=np.uint8).tobytes())
                else:  # this epoch's sample, so a parser that skips the CRC check would even believe it
                    msg = mio.imu_message(self.mav, "raw", boot_us, s.dvel_b_mps / s.dt_s, s.dtheta_b_rad / s.dt_s)
                    self.w.write(mio.flip_crc(self.w.pack(msg, count=False)))

    # ---- receiving ------------------------------------------------------------------------------------------
    def _poll(self) -> int:
        n = 0
        if self.link_down:
            return n
        try:
            while (m := self.conn.recv_msg()) is not None:
                self.handle(m)
                n += 1
        except OSError as e:  # pymavlink re-raises a TCP reset after reporting it
            self._note(f"oserror{e.errno}", f"link error: {e}")
            self._stopped |= isinstance(self.conn, mio.mavutil.mavtcp)  # a TCP client link cannot go on
            return n
        if not n and (closed := mio.stream_closed(self.conn)):
            self._say("TCP peer closed the link" + ("; waiting for the next one" if closed == "tcpin" else ""))
            self._stopped |= closed == "tcp"
        return n

    def handle(self, m: Any) -> None:
        """One message from the link: commands from anyone addressed to us, estimates from our system."""
        name = m.get_type()
        if name == "BAD_DATA":
            self.rx_bad += 1
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        me = self.mav.srcSystem  # our system id (companion-sitl --sysid)
        if src == (me, mio.COMPID):
            return  # our own frames echoed back
        if name == "COMMAND_LONG" and m.target_system in (0, me) and m.target_component in (0, mio.COMPID):
            self._command(m, src)
        elif name == "SET_GPS_GLOBAL_ORIGIN" and m.target_system in (0, me):
            self._set_origin((m.latitude, m.longitude, m.altitude), src)
        if src[0] != me:  # a ground station's traffic is not the companion's
            if name in ESTIMATES:
                self._note(f"sys{src[0]}", f"ignoring estimates from system {src[0]} (ours is {me})")
            return
        self.received[name] = self.received.get(name, 0) + 1
        # Output rates count estimates by their own stamp (sensor time): counted by arrival, a link that queues
        # and then bursts (a pty under load) moves estimates across the window's edges.
        if name == "ATTITUDE":
            t_rx = self._sim(m.time_boot_ms * 1e-3)
        elif name in ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"):
            t_rx = self._sim(m.usec * 1e-6)
        else:
            t_rx = self.now
        self.rx_times.setdefault(name, []).append(t_rx)
        if name == "HEARTBEAT":
            self._note(f"hb{src}", f"heartbeat from {src[0]}:{src[1]} (type {m.type}, autopilot {m.autopilot})")
        elif name == "STATUSTEXT":
            whole = self._statustext_whole(src, m)
            if whole is not None:
                t_s, text = whole
                self.statustexts.append({"t_s": t_s, "severity": int(m.severity), "text": text})
                self._say(f"STATUSTEXT {src[0]}:{src[1]} severity {m.severity}: {text}")
        elif name == "ATTITUDE":
            self.att.append((self._sim(m.time_boot_ms * 1e-3), m.roll, m.pitch, m.yaw))
            self._latency(m.time_boot_ms * 1000)
        elif name == "VISION_POSITION_ESTIMATE":
            self.pos.append((self._sim(m.usec * 1e-6), m.x, m.y, m.z, *mio.origin_rad(self.origin_e7)))
            self._latency(m.usec)
        elif name == "VISION_SPEED_ESTIMATE":
            self.vel["VSE"].append((self._sim(m.usec * 1e-6), m.x, m.y, m.z))
        elif name == "ODOMETRY":
            v = np.array([m.vx, m.vy, m.vz], float)
            if m.child_frame_id == mavlink.MAV_FRAME_BODY_FRD:  # else taken as NED already
                v = quat_to_dcm(np.array(m.q, float)) @ v
            self.vel["ODO"].append((self._sim(m.time_usec * 1e-6), *v.tolist()))

    def _sim(self, t_boot_s: float) -> float:
        return sc.boot_to_sim(t_boot_s, self.now, self.jump_s)

    def _statustext_whole(self, src, m) -> tuple[float, str] | None:
        """(sim time of its first part, the whole text) of a STATUSTEXT, reassembled from MAVLink 2 chunks as a
        ground station does (the same ``id``, ``chunk_seq`` 0, 1, ..., ended by one shorter than 50 characters);
        None while parts are still to come. A part out of sequence starts afresh."""
        cid, text = int(getattr(m, "id", 0) or 0), str(m.text)
        if cid == 0:
            return self.now, text
        key = (src, cid)
        t0, parts = self._chunks.get(key, (self.now, []))
        if int(getattr(m, "chunk_seq", 0)) != len(parts):
            t0, parts = self.now, []
        parts.append(text)
        if len(text) < 50:
            self._chunks.pop(key, None)
            return t0, "".join(parts)
        self._chunks[key] = (t0, parts)
        return None

    def _latency(self, t_us: int) -> None:
        now, keys = time.monotonic(), self._sent_keys
        half = 0.5e6 * max(self.imu_k, 1) / self.imu_rate_hz
        i = bisect.bisect_left(keys, t_us)
        near = [keys[j] for j in (i - 1, i) if 0 <= j < len(keys) and abs(keys[j] - t_us) <= half]
        if near:
            self.lat_ms.append((now - self._sent_at[min(near, key=lambda k: abs(k - t_us))]) * 1e3)

    def _command(self, m: Any, src: tuple[int, int]) -> None:
        result, reply = mavlink.MAV_RESULT_UNSUPPORTED, None
        if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(m.param1), float(m.param2))
        elif m.command == mavlink.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            result = mavlink.MAV_RESULT_ACCEPTED
            reply = mio.gps_global_origin(self.mav, self.origin_e7, max(self._boot_us(self.now), 0))
        self.w.send(mio.command_ack(self.mav, m.command, result, src))
        if reply is not None:
            self.w.send(reply)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        cls = mavlink.mavlink_map.get(msg_id)
        name = cls.msgname if cls is not None else str(msg_id)
        off, default = interval_us < 0, interval_us == 0  # MAVLink: −1 disables, 0 restores the default
        hz = math.inf if off or default else 1e6 / interval_us
        if name == self.imu_name:
            self.imu_k = 0 if off else self._decimation(DEFAULT_IMU_HZ if default else hz)
            shown = f"{self.imu_rate_hz / self.imu_k:g} Hz" if self.imu_k else "off"
        elif name == "GPS_RAW_INT":
            self.gps_k = 0 if off else 1 if default else max(1, round(self.gps_rate_hz / hz))
            shown = f"{self.gps_rate_hz / self.gps_k:g} Hz" if self.gps_k else "off"
        elif name in self.periods_s:
            period = TELEMETRY_S[name] if default else math.inf if off else max(1.0 / hz, 1.0 / self.imu_rate_hz)
            self.periods_s[name] = period
            self._due[name] = math.inf if math.isinf(period) else self.now
            shown = f"{1.0 / period:g} Hz" if not math.isinf(period) else "off"
        else:
            return int(mavlink.MAV_RESULT_UNSUPPORTED)
        self._say(f"SET_MESSAGE_INTERVAL {name}: {shown}")
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def _set_origin(self, e7: tuple[int, int, int], src: tuple[int, int]) -> None:
        if tuple(e7) != self.origin_e7:
            self._say(f"origin set by {src[0]}:{src[1]}: lat {e7[0] * 1e-7:.7f} lon {e7[1] * 1e-7:.7f} alt {e7[2]} mm")
        self.origin_e7 = (int(e7[0]), int(e7[1]), int(e7[2]))
        self.w.send(mio.gps_global_origin(self.mav, self.origin_e7, max(self._boot_us(self.now), 0)))

    # ---- reporting ------------------------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def _note(self, key: str, text: str) -> None:
        if key not in self._noted:
            self._noted.add(key)
            self._say(text)

    def _errors_now(self) -> str:
        if not self.att or not 0.0 <= self.att[-1][0] <= self.truth.traj.duration_s:
            return ""
        t, *eul = self.att[-1]
        e = sc.attitude_errors_deg([eul], self.truth.state([t]).euler_rad)[0]
        return f"  err yaw {e[2]:+.2f} roll {e[0]:+.2f} pitch {e[1]:+.2f} deg"

    def _status(self) -> None:
        now = time.monotonic()
        wall0, sim0, n0 = self._st
        if now - wall0 < 1.0:
            return
        n = self.w.sent.get(self.imu_name, 0)
        self._st = (now, self.now, n)
        rate = (n - n0) / (self.now - sim0) if self.now > sim0 else 0.0
        rx = " ".join(f"{SHORT[k]} {self.received.get(k, 0)}" for k in ESTIMATES)
        self._say(
            f"sim {self.now:7.1f} s  x{(self.now - sim0) / (now - wall0):.1f}  {self.imu_name} {rate:.1f} Hz"
            f"  rx {rx}{self._errors_now()}"
        )

    def score(self) -> dict[str, Any]:
        """Errors of the estimates over sim time ≥ score_after, counts, rates and latency (see the CLI help)."""
        return score_flight(self)
