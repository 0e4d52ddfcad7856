"""`companion replay LOG`: offline replay through the very same ingest adapters and filter as the live service.

LOG is a MAVLink telemetry log (.tlog), an ArduPilot DataFlash log (.bin), or one of our own MCAP recordings
(inputs replayed byte for byte in their recorded order, with the recorded configuration, so a recording of a
live run reproduces that run's estimates exactly). Runs as fast as it can.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.adapters.mavlink_io import mavlink, mavutil
from companion.config import ServiceConfig, config_from_dict, load_config
from companion.nav.rotation import wrap_pi

CSV_COLUMNS = [
    "time_s", "lat_deg", "lon_deg", "alt_m", "vn_mps", "ve_mps", "vd_mps", "roll_deg", "pitch_deg", "yaw_deg",
    "sd_roll_deg", "sd_pitch_deg", "sd_yaw_deg", "sd_n_m", "sd_e_m", "sd_d_m", "sd_vn_mps", "sd_ve_mps", "sd_vd_mps",
    "bgx_rps", "bgy_rps", "bgz_rps", "bax_mps2", "bay_mps2", "baz_mps2",
]  # fmt: skip
MCAP_MAGIC = b"\x89MCAP0\r\n"
DATAFLASH_MAGIC = b"\xa3\x95"


class ReplayError(Exception):
    """A log that cannot be replayed; the message is one line for the user."""


class _Sink:
    def write(self, b: bytes) -> None:
        pass


class _SinkConn:
    """Outputs are built as live and recorded, then dropped; without a recording none are built
    (``mavlink_out``), only the estimates at their epochs."""

    def __init__(self, pack: bool) -> None:
        self.mav = mavlink.MAVLink(_Sink(), srcSystem=1, srcComponent=197)
        self.mavlink_out = pack

    def close(self) -> None:
        pass


@dataclass
class ReplayResult:
    kind: str
    estimates: list[tuple[float, object]] = field(default_factory=list)
    reference: dict[str, list[tuple[float, float, float, float]]] = field(default_factory=dict)  # name → (t, r, p, y)
    statuses: list = field(default_factory=list)
    inputs: Counter = field(default_factory=Counter)
    wall_s: float = 0.0
    imu_samples: int = 0
    first_t: float = math.nan
    last_t: float = math.nan
    service: object = None


def detect_kind(path: Path) -> str:
    try:
        with path.open("rb") as f:
            head = f.read(8)
    except OSError as e:
        raise ReplayError(f"cannot read {path}: {e.strerror}") from None
    if not head:
        raise ReplayError(f"{path} is empty")
    if head.startswith(MCAP_MAGIC[:5]):
        return "mcap"
    if head.startswith(DATAFLASH_MAGIC) or path.suffix.lower() == ".bin":
        return "bin"
    if path.suffix.lower() in (".tlog", ".mavlink", ".log"):
        return "tlog"
    raise ReplayError(f"{path}: not a .tlog, DataFlash .bin or MCAP file")


class Replayer:
    """Feeds a log into a :class:`companion.service.CompanionService` and collects what it produced."""

    def __init__(self, cfg: ServiceConfig, allow_slow_imu: bool = False, progress: bool = True,
                 out_mcap: Path | None = None, imu_instance: int = 0, config_given: bool = False) -> None:  # fmt: skip
        self.cfg = cfg
        self.allow_slow_imu = allow_slow_imu
        self.progress = progress
        self.out_mcap = out_mcap
        self.imu_instance = imu_instance
        self.config_given = config_given  # an MCAP's recorded configuration is used unless one was given

    def _service(self, cfg: ServiceConfig, res: ReplayResult):
        from companion.service import CompanionService

        cfg.zenoh.enabled = False
        rec = None
        if self.out_mcap is not None:
            from companion.config import as_json
            from companion.recording import Recorder, RecordingConfig

            self.out_mcap.parent.mkdir(parents=True, exist_ok=True)
            rec = Recorder(RecordingConfig(directory=str(self.out_mcap.parent), budget_mb=1e9), as_json(cfg))
        svc = CompanionService(cfg, _SinkConn(pack=rec is not None), rec)
        svc.on_estimate = lambda t, est: res.estimates.append((t, est))
        svc.status_sink = res.statuses.append
        svc.target_system = None
        res.service = svc
        return svc

    def _check_rate(self, res: ReplayResult, t: float, what: str) -> None:
        res.imu_samples += 1
        if res.imu_samples == 1:
            res.first_t = t
        res.last_t = t
        if res.imu_samples == 40:
            span = t - res.first_t
            rate = 39 / span if span > 0 else math.inf
            if rate < self.cfg.imu.min_rate_hz and not self.allow_slow_imu:
                raise ReplayError(
                    f"IMU ({what}) arrives at {rate:.1f} Hz, below the {self.cfg.imu.min_rate_hz:.0f} Hz the filter "
                    f"needs; nothing replayed (--allow-slow-imu runs it anyway, labelled degraded)"
                )

    def run(self, path: Path, tracks: Path | None = None) -> ReplayResult:
        kind = detect_kind(path)
        res = ReplayResult(kind)
        t0 = time.perf_counter()
        try:
            if kind == "mcap":
                self._run_mcap(path, res, tracks)
            elif kind == "tlog":
                self._run_tlog(path, res, tracks)
            else:
                self._run_bin(path, res, tracks)
        finally:
            svc = res.service
            if svc is not None and svc.rec is not None:
                svc.rec.close()
                if self.out_mcap is not None and svc.rec.path is not None:
                    svc.rec.path.replace(self.out_mcap)
        res.wall_s = time.perf_counter() - t0
        if res.imu_samples == 0:
            raise ReplayError(f"{path}: no IMU messages ({self._imu_name(kind)}) found")
        nav = res.service.nav
        if nav.counters["gps.received"] == 0:
            raise ReplayError(f"{path}: no GPS messages found ({res.imu_samples} IMU samples, nothing to align with)")
        return res

    def _imu_name(self, kind: str) -> str:
        return (
            f"IMU{'' if self.imu_instance == 0 else self.imu_instance + 1}" if kind == "bin" else self.cfg.imu.message
        )

    def _bar(self, total: int, unit: str):
        from tqdm import tqdm

        return tqdm(total=total, unit=unit, unit_scale=True, disable=not self.progress, leave=False, file=sys.stderr)

    # -- MCAP (ours) -----------------------------------------------------------------------------------
    def _run_mcap(self, path: Path, res: ReplayResult, tracks: Path | None) -> None:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        from companion.proto import recording_pb2
        from companion.recording import TOPIC_MAVLINK_IN, TOPIC_TRACKS_IN

        frames: list[tuple[int, str, bytes]] = []
        cfg = self.cfg
        try:
            with path.open("rb") as f:
                reader = make_reader(f)
                for m in reader.iter_metadata():
                    if m.name == "companion" and "config" in m.metadata and not self.config_given:
                        cfg = config_from_dict(_config_table(json.loads(m.metadata["config"])))
                topics = [TOPIC_MAVLINK_IN, TOPIC_TRACKS_IN]
                for _, _, msg in reader.iter_messages(topics=topics, log_time_order=False):
                    r = recording_pb2.RawFrame.FromString(msg.data)
                    frames.append((r.seq, r.link, r.data))
        except (McapError, EOFError, ValueError, OSError) as e:
            raise ReplayError(
                f"{path}: unreadable or truncated MCAP ({type(e).__name__}); "
                "`companion recover` can save the readable part"
            ) from None
        frames.sort(key=lambda x: x[0])
        extra = _timed(_tracks_from_mcap(tracks)) if tracks is not None else []
        self.cfg = cfg
        svc = self._service(cfg, res)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        with self._bar(len(frames), "msg") as bar:
            ti = 0
            for _, link, data in frames:
                if link == "mavlink":
                    for msg in parser.parse_buffer(data) or []:
                        self._count_imu(msg, res)
                        svc.handle(msg)
                    t_now = _last_t(svc)
                    while ti < len(extra) and extra[ti][0] <= t_now:
                        svc.handle_tracks(extra[ti][1])
                        ti += 1
                else:
                    svc.handle_tracks(data)
                res.inputs[link] += 1
                bar.update()

    def _count_imu(self, msg, res: ReplayResult) -> None:
        if msg.get_type() == self.cfg.imu.message:
            t = msg.time_usec * 1e-6 if hasattr(msg, "time_usec") else msg.time_boot_ms * 1e-3
            self._check_rate(res, t, msg.get_type())

    # -- tlog ------------------------------------------------------------------------------------------
    def _run_tlog(self, path: Path, res: ReplayResult, tracks: Path | None) -> None:
        svc = self._service(self.cfg, res)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ReplayError(f"{path}: cannot read: {e.strerror}") from None
        track_payloads = _timed(_tracks_from_mcap(tracks)) if tracks is not None else []
        ti = 0
        imu_type = self.cfg.imu.message
        inputs = res.inputs
        with self._bar(len(data), "B") as bar:
            last_pos = 0
            for pos, msg in _tlog_messages(data, res):
                mtype = msg.get_type()
                inputs[mtype] += 1
                if mtype == imu_type:
                    self._count_imu(msg, res)
                elif mtype == "SIMSTATE":
                    res.reference.setdefault("SIMSTATE (truth)", []).append(
                        (_last_t(svc), msg.roll, msg.pitch, msg.yaw)
                    )
                elif mtype in ("ATTITUDE", "AHRS2") and msg.get_srcComponent() == 1:
                    t = msg.time_boot_ms * 1e-3 if mtype == "ATTITUDE" else _last_t(svc)
                    res.reference.setdefault(f"autopilot {mtype}", []).append((t, msg.roll, msg.pitch, msg.yaw))
                svc.handle(msg)
                # Tracks join the stream at their own frame time, as they would have arrived live.
                while ti < len(track_payloads) and track_payloads[ti][0] <= _last_t(svc):
                    svc.handle_tracks(track_payloads[ti][1])
                    ti += 1
                if pos - last_pos > 65536:
                    bar.update(pos - last_pos)
                    last_pos = pos

    # -- DataFlash ---------------------------------------------------------------------------------------
    def _run_bin(self, path: Path, res: ReplayResult, tracks: Path | None) -> None:
        from companion.adapters.dataflash_ingest import DataflashImu, boot_time_s, dataflash_gps

        svc = self._service(self.cfg, res)
        try:
            conn = mavutil.mavlink_connection(str(path))
        except Exception as e:
            raise ReplayError(f"{path}: cannot open as a DataFlash log: {e}") from None
        imu = DataflashImu(self.imu_instance, nominal_rate_hz=50.0)
        types = ["IMU", "IMU2", "IMU3", "GPS", "ATT", "AHR2"]
        with self._bar(0, "msg") as bar:
            for msg in _messages(conn, res, types):
                mtype = msg.get_type()
                res.inputs[mtype] += 1
                bar.update()
                if imu.accepts(msg):
                    s = imu.convert(msg)
                    if s is None:
                        svc.counters["imu.malformed"] += 1
                        continue
                    self._check_rate(res, s.time_s, imu.type)
                    svc.process_imu(s)
                elif mtype == "GPS":
                    fix = dataflash_gps(msg, self.cfg.gps.epoch_delay_s)
                    if fix is None:
                        svc.counters["gps.malformed"] += 1
                    elif fix.fix_type < 3:
                        svc.counters["gps.no_3d_fix"] += 1
                    else:
                        svc.process_gps(fix)
                elif mtype in ("ATT", "AHR2"):
                    t = boot_time_s(msg)
                    if t is not None:
                        r, p, y = (math.radians(float(v)) for v in (msg.Roll, msg.Pitch, msg.Yaw))
                        res.reference.setdefault(f"autopilot {mtype}", []).append((t, r, p, y))


def _tlog_messages(data: bytes, res: ReplayResult):
    """(offset, message) of a telemetry log: records of an 8-byte big-endian µs timestamp and one MAVLink 1 or 2
    frame, as MAVProxy and QGroundControl write them. Frames are decoded whole (pymavlink's ``decode``, CRC
    checked), four times faster than its byte-wise stream parser; a record that does not decode is counted and
    the reader resynchronises on the next frame start."""
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    i, n = 0, len(data)
    while i + 8 < n:
        j = i + 8
        magic = data[j]
        if magic == 0xFD and j + 3 <= n:
            size = 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        elif magic == 0xFE and j + 2 <= n:
            size = 8 + data[j + 1]
        else:
            res.inputs["unparsable"] += 1
            i += 1
            continue
        if j + size > n:
            res.inputs["truncated"] += 1
            return
        try:
            msg = mav.decode(bytearray(data[j : j + size]))
        except Exception:  # bad CRC or an unknown message: count and resynchronise
            res.inputs["bad_frame"] += 1
            i += 1
            continue
        i = j + size
        yield i, msg


def _messages(conn, res: ReplayResult, types: list[str] | None = None):
    """pymavlink's messages of a log until its end; a truncated record at the end is counted, not raised."""
    while True:
        try:
            msg = conn.recv_match(type=types)
        except Exception:  # pymavlink raises assorted errors on a cut-off last record
            res.inputs["truncated"] += 1
            return
        if msg is None:
            return
        yield msg


def _last_t(svc) -> float:
    f = svc.nav.filter
    return f.time_s if f is not None else math.nan


def _config_table(d: dict) -> dict:
    """The recorded (asdict) configuration back into a TOML-like table: tuples and arrays as lists."""
    return json.loads(json.dumps(d))


def _timed(payloads: list[bytes]) -> list[tuple[float, bytes]]:
    """(frame time, payload) sorted by time; undecodable payloads keep their place at time 0 (and get counted)."""
    from companion.adapters.tracks_codec import TrackDecodeError, decode_tracks

    out = []
    for p in payloads:
        try:
            out.append((decode_tracks(p).time_s, p))
        except TrackDecodeError:
            out.append((0.0, p))
    return sorted(out, key=lambda x: x[0])


def _tracks_from_mcap(path: Path) -> list[bytes]:
    from mcap.reader import make_reader

    from companion.proto import recording_pb2
    from companion.recording import TOPIC_TRACKS_IN

    out = []
    with path.open("rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=[TOPIC_TRACKS_IN], log_time_order=False):
            out.append(recording_pb2.RawFrame.FromString(msg.data).data)
    return out


def write_csv(path: Path, res: ReplayResult) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for t, e in res.estimates:
            r, p, y = np.degrees(e.euler_rad)
            sr, sp, sy = np.degrees(e.sd_euler_rad)
            w.writerow(
                [f"{t:.6f}", f"{math.degrees(e.lat_rad):.9f}", f"{math.degrees(e.lon_rad):.9f}", f"{e.alt_m:.3f}",
                 *(f"{v:.4f}" for v in e.vel_n_mps), f"{r:.4f}", f"{p:.4f}", f"{y:.4f}", f"{sr:.4f}", f"{sp:.4f}",
                 f"{sy:.4f}", *(f"{v:.3f}" for v in e.sd_pos_n_m), *(f"{v:.4f}" for v in e.sd_vel_n_mps),
                 *(f"{v:.3e}" for v in e.bias_gyro_rps), *(f"{v:.3e}" for v in e.bias_accel_mps2)]
            )  # fmt: skip


def reference_difference(
    res: ReplayResult, name: str, after_s: float, until_s: float = math.inf
) -> dict[str, float] | None:
    """Our attitude minus a reference (interpolated at the reference times), RMS and max [deg], from ``after_s``
    after the first estimate to ``until_s`` of sensor time."""
    ref = res.reference.get(name)
    if not ref or not res.estimates:
        return None
    te = np.array([t for t, _ in res.estimates])
    eul = np.array([e.euler_rad for _, e in res.estimates])
    r = np.array(ref, dtype=float)
    r = r[np.isfinite(r[:, 0]) & (r[:, 0] >= te[0] + after_s) & (r[:, 0] <= min(te[-1], until_s))]
    if len(r) == 0:
        return None
    out = {}
    for k, axis in enumerate(("roll", "pitch", "yaw")):
        d = wrap_pi(np.interp(r[:, 0], te, np.unwrap(eul[:, k])) - r[:, k + 1])
        d = np.degrees(d)
        out[f"{axis}_rms_deg"] = float(np.sqrt(np.mean(d**2)))
        out[f"{axis}_max_deg"] = float(np.max(np.abs(d)))
        out[f"{axis}_mean_deg"] = float(np.mean(d))
    out["n"] = len(r)
    return out


def summary_lines(res: ReplayResult, path: Path) -> list[str]:
    svc = res.service
    nav = svc.nav
    dur = res.last_t - res.first_t
    lines = [
        f"{path.name} ({res.kind}): {dur:.1f} s of sensor time replayed in {res.wall_s:.1f} s "
        f"({res.imu_samples / max(res.wall_s, 1e-9):,.0f} IMU samples/s)",
        f"  IMU {res.imu_samples} samples ({res.imu_samples / dur if dur > 0 else 0:.1f} Hz), "
        f"GPS {nav.counters['gps.received']} fixes, tracks {svc.counters['tracks.received']} frames, "
        f"{len(res.estimates)} estimates, resets {nav.reset_counter}",
    ]
    rej: dict[str, Counter] = {}
    for k, v in nav.counters.items():
        src, _, reason = k.partition(".")
        if src in ("gps_pos", "gps_vel", "vision") and reason not in ("fused", "keyframe", "waiting_baseline"):
            rej.setdefault(src, Counter())[reason] += v
    for src in ("gps_pos", "gps_vel", "vision"):
        fused = nav.counters[f"{src}.fused"]
        why = ", ".join(f"{r} {n}" for r, n in rej.get(src, Counter()).most_common()) or "none rejected"
        lines.append(f"  {src}: fused {fused}; {why}")
    words = ("malformed", "duplicate", "out_of_order", "absurd", "no_3d_fix", "gap", "bad_data")
    dropped = {k: v for k, v in {**svc.counters, **nav.counters}.items() if any(w in k for w in words)}
    if dropped:
        lines.append("  dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(dropped.items())))
    if res.estimates:
        e = res.estimates[-1][1]
        sd = np.degrees(e.sd_euler_rad)
        lines.append(
            f"  final σ: roll {sd[0]:.2f}° pitch {sd[1]:.2f}° yaw {sd[2]:.2f}°, "
            f"position {np.linalg.norm(e.sd_pos_n_m):.2f} m, velocity {np.linalg.norm(e.sd_vel_n_mps):.3f} m/s"
        )
    return lines


def run_replay(args) -> int:
    path = Path(args.log)
    try:
        cfg = load_config(args.config)
    except ValueError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    if args.imu_message:
        cfg.imu.message = args.imu_message
    r = Replayer(cfg, allow_slow_imu=args.allow_slow_imu, progress=not args.quiet,
                 out_mcap=Path(args.out) if args.out else None, imu_instance=args.imu_instance,
                 config_given=args.config is not None)  # fmt: skip
    try:
        res = r.run(path, Path(args.tracks) if args.tracks else None)
    except ReplayError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    for line in summary_lines(res, path):
        print(line)
    if args.allow_slow_imu and res.imu_samples and (res.last_t - res.first_t) > 0:
        rate = res.imu_samples / (res.last_t - res.first_t)
        if rate < cfg.imu.min_rate_hz:
            print(
                f"  DEGRADED: IMU at {rate:.1f} Hz is below {cfg.imu.min_rate_hz:.0f} Hz; estimates are not trustworthy"
            )
    for name in res.reference:
        d = reference_difference(res, name, args.compare_after, args.compare_until)
        if d:
            parts = [
                f"{a} {d[a + '_rms_deg']:.2f}° RMS ({d[a + '_max_deg']:.2f}° max)" for a in ("roll", "pitch", "yaw")
            ]
            span = f"{args.compare_after:.0f} s after the first estimate" + (
                f" to t = {args.compare_until:.0f} s" if math.isfinite(args.compare_until) else ""
            )
            print(f"  vs {name}, {span}: " + ", ".join(parts))
    if args.csv:
        write_csv(Path(args.csv), res)
        print(f"  wrote {args.csv}")
    if args.plot:
        from companion.replay_plots import plot_all

        files = plot_all(res, Path(args.plot), args.compare_after)
        print(f"  wrote {len(files)} figures to {args.plot}")
    return 0
