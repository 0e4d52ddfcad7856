"""`companion replay LOG`: offline replay through the very same ingest adapters and filter as the live service.

LOG is a MAVLink telemetry log (.tlog), an ArduPilot DataFlash log (.bin), a PX4 ULog (.ulg, with the [tools]
extra's pyulog), or one of our own MCAP recordings
(inputs replayed byte for byte in their recorded order, with the recorded configuration, so a recording of a
live run reproduces that run's estimates exactly). Runs as fast as it can, or paced (``--speed``), and can serve
the recording channels live on a Foxglove WebSocket (``--foxglove``).

A log that ends in a cut-off record (a power cut, an interrupted download, a recording whose writer was killed)
is replayed up to the cut; the run then ends with one line saying where the log is cut and how much was read,
and exit status 3 (:data:`EXIT_TRUNCATED`). An unreadable or empty log, one without IMU or GPS, or an IMU too
slow for the filter is refused with one line and exit status 2.
"""

from __future__ import annotations

import contextlib
import csv
import heapq
import io
import json
import logging
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.adapters import ulog_ingest
from companion.adapters.mavlink_ingest import imu_time_s
from companion.adapters.mavlink_io import mavlink
from companion.extras import missing, need, require
from companion.nav.rotation import wrap_pi
from companion.onboard.config import ServiceConfig, config_from_dict, load_config, validate
from companion.record.recover import same_file

CSV_COLUMNS = [
    "time_s", "lat_deg", "lon_deg", "alt_m", "vn_mps", "ve_mps", "vd_mps", "roll_deg", "pitch_deg", "yaw_deg",
    "sd_roll_deg", "sd_pitch_deg", "sd_yaw_deg", "sd_n_m", "sd_e_m", "sd_d_m", "sd_vn_mps", "sd_ve_mps", "sd_vd_mps",
    "bgx_rps", "bgy_rps", "bgz_rps", "bax_mps2", "bay_mps2", "baz_mps2",
    "sd_bgx_rps", "sd_bgy_rps", "sd_bgz_rps", "sd_bax_mps2", "sd_bay_mps2", "sd_baz_mps2",
]  # fmt: skip
# docs/design.md §5: these first, exactly so; the others follow them.
DESIGN_CSV_COLUMNS = CSV_COLUMNS[:13]
MCAP_MAGIC = b"\x89MCAP0\r\n"
DATAFLASH_MAGIC = b"\xa3\x95"
ULOG_MAGIC = b"ULog\x01\x12\x35"
EXIT_REFUSED = 2  # unreadable, empty, no IMU, no GPS, IMU too slow: nothing written
EXIT_TRUNCATED = 3  # the log is cut off: its readable part was replayed (summary, CSV, plots written)
MAX_RATE_STEP_S = 60.0  # a longer forward time step is a clock jump (to UNIX time, a reboot), not a sample interval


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


class Rate:
    """Rate of one input over the whole log, from its own timestamps: sample intervals over their total length.

    Only forward steps of at most :data:`MAX_RATE_STEP_S` count: a repeated stamp is not a new sample, and a step
    backwards (reboot) or a huge one (a clock switching to UNIX time) is not an interval. Gaps in the stream do
    count, so a log with pauses shows its true mean rate."""

    __slots__ = ("first", "intervals", "last", "n", "span_s")

    def __init__(self) -> None:
        self.n = 0
        self.intervals = 0
        self.span_s = 0.0
        self.first = math.nan
        self.last = math.nan

    def add(self, t: float) -> None:
        if self.n == 0:
            self.first = t
        else:
            d = t - self.last
            if 0.0 < d <= MAX_RATE_STEP_S:
                self.intervals += 1
                self.span_s += d
        self.n += 1
        self.last = t

    @property
    def hz(self) -> float:
        return self.intervals / self.span_s if self.span_s > 0 else math.nan


@dataclass
class ReplayResult:
    kind: str
    estimates: list[tuple[float, object]] = field(default_factory=list)
    reference: dict[str, list[tuple[float, float, float, float]]] = field(default_factory=dict)  # name → (t, r, p, y)
    statuses: list = field(default_factory=list)
    inputs: Counter = field(default_factory=Counter)  # messages per type (DataFlash: the whole file's index)
    links: Counter = field(default_factory=Counter)  # MCAP: recorded inputs per link (mavlink, tracks)
    bad: Counter = field(default_factory=Counter)  # undecodable input: unparsable bytes, bad frames
    imu: Rate = field(default_factory=Rate)  # the IMU samples the service takes (configured message and instance)
    gps: Rate = field(default_factory=Rate)  # GPS messages (GPS_RAW_INT; DataFlash GPS), stamped by the receiver
    imu_other_instances: Counter = field(default_factory=Counter)  # the IMU message with another instance id
    truncated: str | None = None  # where the log is cut off and how much of it was read
    wall_s: float = 0.0
    service: object = None

    @property
    def imu_samples(self) -> int:
        return self.imu.n

    @property
    def last_t(self) -> float:
        return self.imu.last


class _NoBar:
    """A progress bar that shows nothing (--quiet, or tqdm not installed)."""

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def update(self, n: int = 1) -> None:
        return None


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
    if head.startswith(ULOG_MAGIC[:4]) or path.suffix.lower() == ".ulg":
        return "ulog"
    if head.startswith(DATAFLASH_MAGIC) or path.suffix.lower() == ".bin":
        return "bin"
    if path.suffix.lower() in (".tlog", ".mavlink", ".log"):
        return "tlog"
    raise ReplayError(f"{path}: not a .tlog, DataFlash .bin, PX4 .ulg or MCAP file")


class Replayer:
    """Feeds a log into a :class:`companion.onboard.service.CompanionService` and collects what it produced."""

    def __init__(self, cfg: ServiceConfig, allow_slow_imu: bool = False, progress: bool = True,
                 out_mcap: Path | None = None, imu_instance: int = 0, config_given: bool = False,
                 foxglove_port: int = 0, speed: float = 0.0) -> None:  # fmt: skip
        self.cfg = cfg
        self.allow_slow_imu = allow_slow_imu
        self.progress = progress
        self.out_mcap = out_mcap
        self.imu_instance = imu_instance
        self.config_given = config_given  # an MCAP's recorded configuration is used unless one was given
        self.foxglove_port = foxglove_port  # > 0: serve the recording channels live on 127.0.0.1:<port>
        self.speed = speed  # > 0: pace the replay to this many times the log's sensor time; 0: as fast as it can
        self.on_server = None  # optional callback(port) once the Foxglove WebSocket is up

    def _service(self, cfg: ServiceConfig, res: ReplayResult):
        from companion.onboard.service import CompanionService

        cfg.zenoh.enabled = False
        rec = None
        if self.out_mcap is not None or self.foxglove_port > 0:
            from companion.onboard.config import as_json
            from companion.record.recording import Recorder, RecordingConfig

            files = self.out_mcap is not None
            if files:
                self.out_mcap.parent.mkdir(parents=True, exist_ok=True)
            rc = RecordingConfig(directory=str(self.out_mcap.parent) if files else ".", budget_mb=1e9, files=files,
                                 foxglove_port=self.foxglove_port)  # fmt: skip
            try:
                rec = Recorder(rc, as_json(cfg), retry=False)  # --out is the whole replay or nothing
            except OSError as e:
                raise ReplayError(e.strerror or str(e)) from None
            if rec.server_port is not None and self.on_server is not None:
                self.on_server(rec.server_port)
        svc = CompanionService(cfg, _SinkConn(pack=rec is not None), rec, replay=True)
        # The IMU message and instance the service takes (rates are per instance); imu.message "auto" can change
        # the message (HEARTBEAT, arrival), so it is asked each time.
        self._accepts = lambda m: svc.ingest.accepts(m)
        svc.on_estimate = lambda t, est: res.estimates.append((t, est))
        svc.status_sink = res.statuses.append
        res.service = svc
        return svc

    def run(self, path: Path, tracks: Path | None = None) -> ReplayResult:
        """Replays LOG; raises :class:`ReplayError` (nothing written) when it cannot be used. A cut-off log is
        replayed up to the cut and ``res.truncated`` says where."""
        for given in (path, tracks):
            if given is not None and self.out_mcap is not None and same_file(given, self.out_mcap):
                raise ReplayError(f"--out {self.out_mcap} is the input {given} itself; give another output")
        kind = detect_kind(path)
        why = need("reading an MCAP recording", "mcap") if kind == "mcap" or tracks is not None else None
        if why is None and kind == "ulog":
            why = need("reading a PX4 ULog", "pyulog")
        if why is not None:
            raise ReplayError(why)
        res = ReplayResult(kind)
        import companion.onboard.service  # noqa: F401  (its imports, scipy's among them, are start-up: not on the clock)

        if self.progress and not missing("tqdm"):
            import tqdm  # noqa: F401

        t0 = time.perf_counter()
        try:
            if kind == "mcap":
                self._run_mcap(path, res, tracks)
            elif kind == "tlog":
                self._run_tlog(path, res, tracks)
            elif kind == "ulog":
                self._run_ulog(path, res)
            else:
                self._run_bin(path, res, tracks)
        finally:
            svc = res.service
            failed = None
            if svc is not None and svc.rec is not None:
                svc.rec.close()
                if svc.rec.write_errors:
                    failed = svc.rec.last_error
                    if svc.rec.path is not None:
                        svc.rec.path.unlink(missing_ok=True)  # a part of the replay is no --out
                elif self.out_mcap is not None and svc.rec.path is not None:
                    svc.rec.path.replace(self.out_mcap)
        if failed is not None:
            raise ReplayError(f"--out {self.out_mcap}: cannot be written: {failed}")
        res.wall_s = time.perf_counter() - t0
        try:
            self._check(path, res)
        except ReplayError:
            if self.out_mcap is not None:
                self.out_mcap.unlink(missing_ok=True)  # a refused log writes nothing
            raise
        return res

    def _check(self, path: Path, res: ReplayResult) -> None:
        cut = f"; the log is also {res.truncated}" if res.truncated else ""
        if not res.inputs:
            what = "no MAVLink input recorded in it" if res.kind == "mcap" else "nothing decodable in its "
            what += "" if res.kind == "mcap" else f"{path.stat().st_size:,} bytes"
            raise ReplayError(
                f"{path}: no {self._imu_name(res.kind, res)} messages: {what}{cut if res.kind == 'mcap' else ''}"
            )
        if res.imu.n == 0:
            raise ReplayError(f"{path}: {self._no_imu(res)}{cut}")
        rate, need = res.imu.hz, self.cfg.imu.min_rate_hz
        if not rate >= need and not self.allow_slow_imu:
            what = self._imu_name(res.kind, res)
            got = f"{rate:.1f} Hz" if math.isfinite(rate) else "no measurable rate"
            raise ReplayError(
                f"{path}: IMU ({what}) at {got} ({res.imu.n} samples over {res.imu.span_s:.1f} s), below the "
                f"{need:.0f} Hz the filter needs; refused (--allow-slow-imu runs it anyway, labelled degraded){cut}"
            )
        svc = res.service
        if svc.nav.counters["gps.received"] == 0:
            if res.gps.n:
                c = svc.counters + svc.nav.counters
                reasons = ", ".join(f"{k[4:]} {v}" for k, v in sorted(c.items()) if k.startswith("gps.") and v)
                why = f"{res.gps.n} GPS messages, none usable ({reasons})"
            else:
                like = _listing(res.inputs, lambda k: "GPS" in k.upper() or "GLOBAL_POSITION" in k.upper()) or "none"
                gps = {"bin": "GPS", "ulog": "vehicle_gps_position or sensor_gps"}.get(res.kind, "GPS_RAW_INT")
                why = f"no {gps} messages (GPS-like ones found: {like})"
            raise ReplayError(f"{path}: {why}; {res.imu.n} IMU samples, nothing to align with{cut}")

    def _no_imu(self, res: ReplayResult) -> str:
        """What the log has instead of the IMU asked for: IMU-like messages, the other instances, the rest."""
        want = self._imu_name(res.kind, res)
        inst = ""
        if res.imu_other_instances:
            ids = ", ".join(f"id {i}: {n}" for i, n in sorted(res.imu_other_instances.items()))
            mine = self.imu_instance if res.kind in ("bin", "ulog") else self.cfg.imu.instance
            inst = f" of instance {mine} ({want} of other instances: {ids})"
        like = _listing(res.inputs, lambda k: "IMU" in k) or "none"
        other = _listing(res.inputs, lambda k: "IMU" not in k, 6)
        if res.kind == "ulog":
            return f"no {want} data{inst}; topics read: {_listing(res.inputs, lambda k: True) or 'none'}"
        hint = "--imu-instance N" if res.kind == "bin" else "--imu-message NAME (imu.instance: the instance)"
        return (
            f"no {want} messages{inst}; IMU-like ones found: {like}; other messages: {other} "
            f"({res.inputs.total():,} in all); {hint} picks another IMU"
        )

    def _imu_name(self, kind: str, res: ReplayResult | None = None) -> str:
        if kind == "bin":
            return f"IMU{'' if self.imu_instance == 0 else self.imu_instance + 1}"
        if kind == "ulog":
            return "sensor_combined or vehicle_imu"
        svc = res.service if res is not None else None
        return svc.ingest.message if svc is not None else self.cfg.imu.message

    def _paced(self, items: Iterable, res: ReplayResult) -> Iterable:
        """``items`` as they are, or (``--speed``) released no faster than the log's sensor time allows."""
        return items if self.speed <= 0 else _pace(items, res.imu, self.speed)

    def _bar(self, total: int, unit: str):
        if not self.progress or missing("tqdm"):  # tqdm is the [tools] extra's: without it, no bar
            return _NoBar()
        from tqdm import tqdm

        return tqdm(total=total, unit=unit, unit_scale=True, disable=not self.progress, leave=False, file=sys.stderr)

    # -- MCAP (ours) -----------------------------------------------------------------------------------
    def _run_mcap(self, path: Path, res: ReplayResult, tracks: Path | None) -> None:
        from companion.onboard.gcs import GroundStation
        from companion.record.recording import TOPIC_CONTROL_IN, TOPIC_MAVLINK_IN, TOPIC_TRACKS_IN

        read = _read_mcap(path, (TOPIC_MAVLINK_IN, TOPIC_TRACKS_IN, TOPIC_CONTROL_IN))
        _cut(res, read.truncated)
        cfg = self.cfg
        if "config" in read.metadata and not self.config_given:
            try:
                cfg = config_from_dict(_config_table(json.loads(read.metadata["config"])))
            except ValueError as e:  # ConfigError, JSONDecodeError: e.g. a recording by another version
                raise ReplayError(f"{path}: its recorded configuration is not usable ({e}); --config FILE replays "
                                  "it with another") from None  # fmt: skip
        frames = [(r.seq, r.link, r.data, r.recv_mono_ns * 1e-9) for r in _raw_frames(read.messages, res)]
        frames.sort(key=lambda x: x[0])
        extra = _timed(self._tracks_from_mcap(tracks, res)) if tracks is not None else []
        self.cfg = cfg
        svc = self._service(cfg, res)
        control = GroundStation.for_replay(cfg, svc)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        inputs, gps_add = res.inputs, res.gps.add
        with self._bar(len(frames), "msg") as bar:
            ti = 0
            for _, link, data, recv_s in self._paced(frames, res):
                if link == "mavlink":
                    for msg in parser.parse_buffer(data) or []:
                        mtype = msg.get_type()
                        inputs[mtype] += 1
                        if mtype == svc.ingest.message:
                            self._count_imu(msg, res)
                        elif mtype == "GPS_RAW_INT":
                            gps_add(msg.time_usec * 1e-6)
                        svc.handle(msg, recv_s)
                    t_now = _last_t(svc)
                    while ti < len(extra) and extra[ti][0] <= t_now:
                        svc.handle_tracks(extra[ti][1])
                        ti += 1
                elif link == "control":
                    try:
                        event = json.loads(data)
                    except ValueError:
                        event = None
                    if not control.apply_recorded(event):
                        res.bad["bad_control_records"] += 1
                else:
                    svc.handle_tracks(data)
                res.links[link] += 1
                bar.update()

    def _count_imu(self, msg, res: ReplayResult) -> None:
        """One message of the configured IMU type: a sample of the rate if the service takes it (its instance)."""
        if self._accepts(msg):
            res.imu.add(imu_time_s(msg))
        else:
            res.imu_other_instances[getattr(msg, "id", 0)] += 1

    def _tracks_from_mcap(self, path: Path, res: ReplayResult) -> list[bytes]:
        from companion.record.recording import TOPIC_TRACKS_IN

        read = _read_mcap(path, (TOPIC_TRACKS_IN,))
        if read.truncated:
            _cut(res, f"--tracks {path}: {read.truncated}")
        return [r.data for r in _raw_frames(read.messages, res)]

    # -- tlog ------------------------------------------------------------------------------------------
    def _run_tlog(self, path: Path, res: ReplayResult, tracks: Path | None) -> None:
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ReplayError(f"{path}: cannot read: {e.strerror}") from None
        track_payloads = _timed(self._tracks_from_mcap(tracks, res)) if tracks is not None else []
        svc = self._service(self.cfg, res)
        ti = 0
        inputs, gps_add, count_imu = res.inputs, res.gps.add, self._count_imu
        skip = None
        if svc.only_counts():
            def on_skip(name: str, src: int) -> None:
                inputs[name] += 1
                svc.count_unhandled(name, src)

            skip = (skipped_ids(svc.HANDLED | REPLAY_REFERENCES), on_skip)
        with self._bar(len(data), "B") as bar:
            last_pos = 0
            for pos, msg in self._paced(_tlog_messages(data, res, skip), res):
                mtype = msg.get_type()
                inputs[mtype] += 1
                if mtype == svc.ingest.message:
                    count_imu(msg, res)
                elif mtype == "GPS_RAW_INT":
                    gps_add(msg.time_usec * 1e-6)
                elif mtype == "SIMSTATE":
                    res.reference.setdefault("SIMSTATE (truth)", []).append(
                        (_last_t(svc), msg.roll, msg.pitch, msg.yaw)
                    )
                elif mtype in ("ATTITUDE", "AHRS2") and msg.get_srcComponent() == 1:
                    t = msg.time_boot_ms * 1e-3 if mtype == "ATTITUDE" else _last_t(svc)
                    res.reference.setdefault(f"autopilot {mtype}", []).append((t, msg.roll, msg.pitch, msg.yaw))
                svc.handle(msg, msg._timestamp)  # host-time decisions on the log's own receive times
                # Tracks join the stream at their own frame time, as they would have arrived live.
                while ti < len(track_payloads) and track_payloads[ti][0] <= _last_t(svc):
                    svc.handle_tracks(track_payloads[ti][1])
                    ti += 1
                if pos - last_pos > 65536:
                    bar.update(pos - last_pos)
                    last_pos = pos

    # -- DataFlash ---------------------------------------------------------------------------------------
    def _run_bin(self, path: Path, res: ReplayResult, tracks: Path | None) -> None:
        from pymavlink.DFReader import DFReader_binary

        from companion.adapters.dataflash_ingest import DataflashImu, boot_time_s, dataflash_gps

        try:
            with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
                conn = DFReader_binary(str(path))  # its indexer's complaints would break the one-line rule
        except Exception as e:
            raise ReplayError(f"{path}: cannot read as a DataFlash log ({type(e).__name__}: {e})") from None
        # The index covers the whole file: every message type and count, and where the last record ends.
        names = getattr(conn, "id_to_name", {})
        counts = getattr(conn, "counts", None) or []
        res.inputs.update({names.get(i, f"type {i}"): n for i, n in enumerate(counts) if n > 0})
        _cut(res, _dataflash_cut(conn))
        svc = self._service(self.cfg, res)
        imu = DataflashImu(self.imu_instance, nominal_rate_hz=50.0)
        self._accepts = imu.accepts
        types = ["IMU", "IMU2", "IMU3", "GPS", "ATT", "AHR2"]
        imu_add, gps_add = res.imu.add, res.gps.add
        with self._bar(sum(res.inputs[t] for t in types), "msg") as bar:
            for msg in self._paced(_messages(conn, res, types), res):
                mtype = msg.get_type()
                bar.update()
                if imu.accepts(msg):
                    s = imu.convert(msg)
                    if s is None:
                        svc.counters["imu.malformed"] += 1
                        continue
                    imu_add(s.time_s)
                    svc.process_imu(s)
                elif mtype == "GPS":
                    fix = dataflash_gps(msg, self.cfg.gps.epoch_delay_s)
                    if fix is None:
                        svc.counters["gps.malformed"] += 1
                        continue
                    gps_add(fix.time_s)
                    if fix.fix_type < 3:
                        svc.counters["gps.no_3d_fix"] += 1
                    else:
                        svc.process_gps(fix)
                elif mtype in ("ATT", "AHR2"):
                    t = boot_time_s(msg)
                    if t is not None:
                        r, p, y = (math.radians(float(v)) for v in (msg.Roll, msg.Pitch, msg.Yaw))
                        res.reference.setdefault(f"autopilot {mtype}", []).append((t, r, p, y))
                elif mtype == "IMU":  # newer logs: every instance in IMU, with an instance field I
                    res.imu_other_instances[getattr(msg, "I", 0)] += 1

    # -- PX4 ULog ----------------------------------------------------------------------------------------------
    def _run_ulog(self, path: Path, res: ReplayResult) -> None:
        from pyulog import ULog  # the [tools] extra's

        u = ulog_ingest

        try:
            data = path.read_bytes()
        except OSError as e:
            raise ReplayError(f"{path}: cannot read: {e.strerror}") from None
        if not data.startswith(ULOG_MAGIC[:4]):
            raise ReplayError(f"{path}: not a PX4 ULog (no ULog header)")
        try:
            with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
                log = ULog(io.BytesIO(data), [*u.IMU_TOPICS, *u.GPS_TOPICS, u.ATTITUDE_TOPIC])  # it prints doubts
        except Exception as e:  # ULogException, and a damaged definitions section's struct/Index/ValueError
            raise ReplayError(f"{path}: cannot read as a PX4 ULog ({type(e).__name__}: {e})") from None
        _cut(res, _ulog_cut(data))
        if log.file_corruption:
            res.bad["ulog_corruption"] += 1  # pyulog skipped bytes to the next sync marker
        topics = {}
        for d in log.data_list:
            topics[(d.name, d.multi_id)] = d.data
            res.inputs[d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"] += len(d.data["timestamp"])
        imu_topic = next((t for t in u.IMU_TOPICS if (t, self.imu_instance) in topics), None)
        if imu_topic is None:
            for (name, inst), d in topics.items():
                if name in u.IMU_TOPICS:
                    res.imu_other_instances[inst] += len(d["timestamp"])
        gps_topic = next((t for t in u.GPS_TOPICS if (t, 0) in topics), None)
        svc = self._service(self.cfg, res)
        try:
            imu = [] if imu_topic is None else u.imu_samples(imu_topic, topics[(imu_topic, self.imu_instance)])
            imu_events = ((s.time_s if s is not None else -math.inf, 0, s) for s in imu)
            gps = [] if gps_topic is None else u.gps_fixes(topics[(gps_topic, 0)], self.cfg.gps.epoch_delay_s)
            gps_events = ((pub, 1, fix) for pub, fix in gps)
            if (u.ATTITUDE_TOPIC, 0) in topics:
                att = res.reference.setdefault(f"autopilot {u.ATTITUDE_TOPIC}", [])
                att.extend(u.attitude_euler(topics[(u.ATTITUDE_TOPIC, 0)]))
        except (KeyError, ValueError) as e:  # a topic without the fields of any PX4 version we know
            raise ReplayError(f"{path}: a ULog topic lacks the fields needed ({type(e).__name__}: {e})") from None
        imu_add, gps_add = res.imu.add, res.gps.add
        total = sum(res.inputs[t] for t in (imu_topic, gps_topic) if t is not None)
        with self._bar(total, "msg") as bar:
            # GPS by its publication time: when the fix was there to be used live
            for _, kind, x in self._paced(heapq.merge(imu_events, gps_events, key=lambda e: e[:2]), res):
                bar.update()
                if kind == 0:
                    if x is None:
                        svc.counters["imu.malformed"] += 1
                        continue
                    imu_add(x.time_s)
                    svc.process_imu(x)
                elif x is None:
                    svc.counters["gps.malformed"] += 1
                else:
                    gps_add(x.time_s)
                    if x.fix_type < 3:
                        svc.counters["gps.no_3d_fix"] += 1
                    else:
                        svc.process_gps(x)


def _ulog_cut(data: bytes) -> str | None:
    """Where a ULog's last message runs past the end of the file (every message: size u16, type u8, payload)."""
    pos, n, end = 16, 0, len(data)
    if end < 16:
        return f"truncated in its 16-byte header ({end} bytes)"
    size = 3
    while pos + 3 <= end:
        size = 3 + (data[pos] | data[pos + 1] << 8)
        if pos + size > end:
            break
        pos, n = pos + size, n + 1
    if pos == end:
        return None
    left = f"{end - pos} of its {size} bytes" if end - pos >= 3 else f"in its header, {end - pos} of 3 bytes"
    return (
        f"truncated at byte {pos:,} of {end:,}: its last message is cut off ({left}); the {n:,} messages before it "
        "were replayed"
    )


def _raw_frames(messages: list[tuple[str, bytes]], res: ReplayResult) -> list:
    """The ``companion.v1.RawFrame`` records of an MCAP's (topic, data) messages; a damaged one is counted
    (``bad_records``) and skipped."""
    from companion.proto import recording_pb2

    out = []
    for _, data in messages:
        try:
            out.append(recording_pb2.RawFrame.FromString(data))
        except Exception:  # protobuf's DecodeError and friends
            res.bad["bad_records"] += 1
    return out


def _cut(res: ReplayResult, text: str | None) -> None:
    if text:
        res.truncated = text if res.truncated is None else f"{res.truncated}; {text}"


def _tlog_messages(data: bytes, res: ReplayResult, skip: Skip | None = None) -> Iterator[tuple[int, object]]:
    """(offset, message) of a telemetry log: records of an 8-byte big-endian µs timestamp and one MAVLink 1 or 2
    frame, as MAVProxy and QGroundControl write them. Frames are decoded whole (pymavlink's ``decode``, CRC
    checked), four times faster than its byte-wise stream parser; a record that does not decode is counted and
    the reader resynchronises on the next frame start. When the log does not end with a complete record,
    ``res.truncated`` says where it is cut and how much was read. ``skip``: (message ids, callback): a frame with
    one of those ids is not decoded, only CRC-checked (:func:`skippable_frame`), and passed to the callback as
    (message name, source system) instead of being yielded."""
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    i, n = 0, len(data)
    good = 0  # end of the last record that decoded
    skipped = bad_frames = 0  # since that record: counted as undecodable only if a good record follows
    while i + 8 < n:
        j = i + 8
        magic = data[j]
        if magic == 0xFD and j + 3 <= n:
            size = 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        elif magic == 0xFE and j + 2 <= n:
            size = 8 + data[j + 1]
        else:
            skipped += 1
            i += 1
            continue
        if j + size > n:  # runs past the end: the cut-off last record, or a false frame start close to the end
            skipped += 1
            i += 1
            continue
        if skip is not None and (hit := skippable_frame(data, j, size, skip[0])) is not None:
            if skipped or bad_frames:
                res.bad["unparsable_bytes"] += skipped
                res.bad["bad_frames"] += bad_frames
                skipped = bad_frames = 0
            i = good = j + size
            skip[1](*hit)
            continue
        try:
            msg = mav.decode(bytearray(data[j : j + size]))
        except Exception:  # bad CRC or an unknown message: count and resynchronise
            bad_frames += 1
            i += 1
            continue
        if skipped or bad_frames:
            res.bad["unparsable_bytes"] += skipped
            res.bad["bad_frames"] += bad_frames
            skipped = bad_frames = 0
        msg._timestamp = int.from_bytes(data[i : i + 8], "big") * 1e-6  # the record's host time (pymavlink's field)
        i = good = j + size
        yield i, msg
    if good < n:
        _cut(res, _tlog_cut(data, good, res.inputs.total()))


# Messages the replay itself reads (the autopilot's attitude and the simulator's truth, for the comparison).
REPLAY_REFERENCES = frozenset({"SIMSTATE", "ATTITUDE", "AHRS2"})
Skip = tuple[frozenset[int], Callable[[str, int], None]]


def skipped_ids(keep: frozenset[str]) -> frozenset[int]:
    """The message ids of the dialect whose names are not in ``keep``."""
    return frozenset(i for i, cls in mavlink.mavlink_map.items() if cls.msgname not in keep)


def skippable_frame(data: bytes, j: int, size: int, ids: frozenset[int]) -> tuple[str, int] | None:
    """(name, source system) of the MAVLink frame ``data[j : j + size]`` when its id is in ``ids`` and its CRC
    (pymavlink's, with the message's crc_extra) is right; else None, and the frame goes to pymavlink's decode (an
    id we keep, or a bad frame: decode counts it as it always did). A peek at the header, no unpacking."""
    if data[j] == 0xFD:
        msgid = data[j + 7] | data[j + 8] << 8 | data[j + 9] << 16
        src, end = data[j + 5], j + size - (13 if data[j + 2] & 1 else 0)  # the signature follows the CRC
    else:
        msgid, src, end = data[j + 5], data[j + 3], j + size
    if msgid not in ids:
        return None
    cls = mavlink.mavlink_map[msgid]
    crc = mavlink.x25crc(data[j + 1 : end - 2] + bytes((cls.crc_extra,))).crc
    if crc != data[end - 2] | data[end - 1] << 8:
        return None
    return cls.msgname, src


def _tlog_cut(data: bytes, good: int, n_msgs: int) -> str:
    n = len(data)
    tail, j = n - good, good + 8
    if tail <= 8:
        what = f"its last record is cut off in its timestamp ({tail} of 8 bytes)"
    elif data[j] == 0xFD and j + 3 <= n:
        size = 8 + 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        what = f"its last record is cut off ({tail} of its {size} bytes)"
    elif data[j] == 0xFE and j + 2 <= n:
        what = f"its last record is cut off ({tail} of its {8 + 8 + data[j + 1]} bytes)"
    else:
        what = f"its last {tail:,} bytes are not a MAVLink record"
    return f"truncated at byte {good:,} of {n:,}: {what}; the {n_msgs:,} messages before it were replayed"


def _dataflash_cut(conn) -> str | None:
    """Where a DataFlash log is cut, from pymavlink's index: a last record shorter than its format, or a record
    header begun after the last complete one. Padding after the last record (block logs) is not a cut."""
    offsets = getattr(conn, "offsets", None)
    if not offsets or not any(offsets):
        return None
    size = conn.data_len
    ofs, t = max((o[-1], t) for t, o in enumerate(offsets) if o)
    fmt = conn.formats.get(t)
    if fmt is None:
        return None
    n = sum(conn.counts)
    end = ofs + fmt.len
    if end > size:
        name = conn.id_to_name.get(t, f"type {t}")
        return (f"truncated at byte {ofs:,} of {size:,}: its last record ({name}, {fmt.len} bytes) has only "
                f"{size - ofs} of them; the {n - 1:,} records before it were read")  # fmt: skip
    rest = bytes(conn.data_map[end:size]) if size - end <= 3 else b""
    if rest and DATAFLASH_MAGIC.startswith(rest[:2]):
        return (f"truncated at byte {end:,} of {size:,}: a record begins there with {len(rest)} of its "
                f"3 header bytes; the {n:,} records before it were read")  # fmt: skip
    return None


def _messages(conn, res: ReplayResult, types: list[str] | None = None):
    """pymavlink's messages of a log until its end; a record it cannot parse ends the replay and is reported."""
    while True:
        try:
            msg = conn.recv_match(type=types)
        except Exception as e:  # pymavlink raises assorted errors on a damaged record
            where = getattr(conn, "offset", None)
            at = f" at byte {where:,} of {conn.data_len:,}" if where is not None else ""
            _cut(res, f"unreadable record{at} ({type(e).__name__}); the records before it were replayed")
            return
        if msg is None:
            return
        yield msg


def _pace(items: Iterable, clock: Rate, speed: float) -> Iterator:
    """Releases ``items`` so that the log's sensor time (the latest IMU stamp) runs at ``speed`` × wall time. A
    step backwards or more than 5 s off the pace (a gap in the log, a slow stretch) re-anchors instead of waiting."""
    t0 = w0 = math.nan
    for x in items:
        t = clock.last
        if t == t:
            now = time.monotonic()
            wait = (t - t0) / speed - (now - w0)
            if not -5.0 <= wait <= 5.0:  # also the first stamp: t0 is NaN
                t0, w0 = t, now
            elif wait > 0.001:
                time.sleep(wait)
        yield x


@dataclass
class _McapRead:
    metadata: dict[str, str]  # the "companion" metadata record
    messages: list[tuple[str, bytes]]  # (topic, data) of the topics asked for, in file order
    truncated: str | None


class _CountingReader:
    def __init__(self, f) -> None:
        self.f = f
        self.n = 0

    def read(self, k: int = -1) -> bytes:
        b = self.f.read(k)
        self.n += len(b)
        return b


def _read_mcap(path: Path, topics: tuple[str, ...]) -> _McapRead:
    """An MCAP file record by record (no summary or index needed): a recording whose writer was killed reads up
    to its last complete chunk, and ``truncated`` says where it stops. Unreadable from the start: ReplayError."""
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    out = _McapRead({}, [], None)
    channels: dict[int, str] = {}
    records = messages = good = 0
    footer = False
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            cr = _CountingReader(f)
            try:
                for rec in StreamReader(cr).records:
                    good = cr.n
                    records += 1
                    if isinstance(rec, Message):
                        messages += 1
                        topic = channels.get(rec.channel_id)
                        if topic is not None:
                            out.messages.append((topic, rec.data))
                    elif isinstance(rec, Channel):
                        if rec.topic in topics:
                            channels[rec.id] = rec.topic
                    elif isinstance(rec, Metadata):
                        if rec.name == "companion":
                            out.metadata.update(rec.metadata)
                    elif isinstance(rec, Footer):
                        footer = True
            except Exception as e:  # mcap's EndOfFile, InvalidMagic, RecordLengthLimitExceeded, struct errors, ...
                if records == 0:
                    raise ReplayError(f"{path}: unreadable MCAP ({type(e).__name__} at byte {cr.n:,} of {size:,}); "
                                      "not one record could be read") from None  # fmt: skip
    except OSError as e:
        raise ReplayError(f"{path}: cannot read: {e.strerror}") from None
    if not footer:
        out.truncated = (
            f"truncated at byte {good:,} of {size:,}: no footer (its writer did not close it) and the last "
            f"{size - good:,} bytes are an incomplete record; the {messages:,} messages before it were read "
            "(`companion recover` makes it a valid MCAP for other tools)"
        )
    return out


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
                 *(f"{v:.3e}" for v in e.bias_gyro_rps), *(f"{v:.3e}" for v in e.bias_accel_mps2),
                 *(f"{v:.3e}" for v in e.sd_bias_gyro_rps), *(f"{v:.3e}" for v in e.sd_bias_accel_mps2)]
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


def _hz(r: Rate) -> str:
    return f"{r.hz:.1f} Hz" if math.isfinite(r.hz) else "no rate"


def _listing(counts: Counter, keep, top: int = 8) -> str:
    """'NAME count, ...' of the most frequent names that ``keep`` accepts (and how many more there are)."""
    items = [(k, n) for k, n in counts.most_common() if keep(k) and k != "BAD_DATA"]
    text = ", ".join(f"{k} {n:,}" for k, n in items[:top])
    return text + (f" and {len(items) - top} more types" if len(items) > top else "")


def summary_lines(res: ReplayResult, path: Path) -> list[str]:
    svc = res.service
    nav = svc.nav
    dur = res.imu.span_s
    tracks = svc.counters["tracks.received"]
    lines = [
        f"{path.name} ({res.kind}): {dur:.1f} s of sensor time replayed in {res.wall_s:.1f} s "
        f"({res.imu_samples / max(res.wall_s, 1e-9):,.0f} IMU samples/s)",
        f"  IMU {res.imu.n} samples ({_hz(res.imu)}), GPS {res.gps.n} messages ({_hz(res.gps)}; "
        f"{nav.counters['gps.received']} fixes to the filter), tracks {tracks} frames"
        f"{f' ({tracks / dur:.1f} Hz mean)' if tracks and dur > 0 else ''}, {len(res.estimates)} estimates, "
        f"resets {nav.reset_counter}",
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
    words = ("malformed", "duplicate", "out_of_order", "absurd", "no_3d_fix", "gap", "bad_data", "bad_crc")
    dropped = {k: v for k, v in {**svc.counters, **nav.counters}.items() if any(w in k for w in words)}
    dropped |= {f"log.{k}": v for k, v in res.bad.items() if v}
    if dropped:
        lines.append("  dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(dropped.items())))
    if res.estimates:
        e = res.estimates[-1][1]
        sd = np.degrees(e.sd_euler_rad)
        lines.append(
            f"  final σ: roll {sd[0]:.2f}° pitch {sd[1]:.2f}° yaw {sd[2]:.2f}°, "
            f"position {np.linalg.norm(e.sd_pos_n_m):.2f} m, velocity {np.linalg.norm(e.sd_vel_n_mps):.3f} m/s, "
            f"gyro bias {np.degrees(np.linalg.norm(e.sd_bias_gyro_rps)) * 3600:.1f}°/h, "
            f"accelerometer bias {np.linalg.norm(e.sd_bias_accel_mps2) * 1e3:.1f} mm/s²"
        )
    return lines


class _HeldWarnings(logging.Handler):
    """The service's warnings during a replay, held back and printed after it: a refusal stays one line, and the
    progress bar is not broken up."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(f"{record.levelname.lower()}: {record.getMessage()}")


def run_replay(args) -> int:
    path = Path(args.log)
    try:
        cfg = load_config(args.config)
    except ValueError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    if args.imu_message:
        cfg.imu.message = args.imu_message
        try:
            validate(cfg)
        except ValueError as e:  # ConfigError, naming imu.message and what it may be
            print(f"companion: error: --imu-message: {e}", file=sys.stderr)
            return EXIT_REFUSED
    port = getattr(args, "foxglove", None) or 0
    speed = getattr(args, "speed", None)
    if speed is None:
        speed = 1.0 if port else 0.0  # a live view is watched in real time unless --speed says otherwise
    if not 0 <= port <= 65535 or not speed >= 0:
        print("companion: error: --foxglove PORT must be 1..65535 and --speed X at least 0", file=sys.stderr)
        return EXIT_REFUSED
    r = Replayer(cfg, allow_slow_imu=args.allow_slow_imu, progress=not args.quiet,
                 out_mcap=Path(args.out) if args.out else None, imu_instance=args.imu_instance,
                 config_given=args.config is not None, foxglove_port=port, speed=speed)  # fmt: skip
    pace = "as fast as it can" if speed == 0 or math.isinf(speed) else f"at {speed:g}× real time"
    r.on_server = lambda p: print(f"live Foxglove view on ws://127.0.0.1:{p}, replaying {pace}", file=sys.stderr,
                                  flush=True)  # fmt: skip
    if args.csv:
        for given in (args.log, args.tracks):
            if given and same_file(Path(given), Path(args.csv)):
                print(f"companion: error: --csv {args.csv} is the input {given} itself; give another output",
                      file=sys.stderr)  # fmt: skip
                return EXIT_REFUSED
    if args.plot and not require("--plot", "matplotlib"):
        return EXIT_REFUSED
    held = _HeldWarnings()
    root = logging.getLogger()
    root.addHandler(held)
    try:
        res = r.run(path, Path(args.tracks) if args.tracks else None)
    except ReplayError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return EXIT_REFUSED
    finally:
        root.removeHandler(held)
    for line in held.lines[:20]:
        print(f"companion: {line}", file=sys.stderr)
    if len(held.lines) > 20:
        print(f"companion: ... and {len(held.lines) - 20} more warnings", file=sys.stderr)
    for line in summary_lines(res, path):
        print(line)
    min_rate = r.cfg.imu.min_rate_hz  # an MCAP recording brings its own configuration
    if args.allow_slow_imu and not res.imu.hz >= min_rate:
        print(f"  DEGRADED: IMU at {_hz(res.imu)} is below {min_rate:.0f} Hz; estimates are not trustworthy")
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
        from companion.analysis.replay_plots import plot_all

        files = plot_all(res, Path(args.plot), args.compare_after)
        print(f"  wrote {len(files)} figures to {args.plot}")
    if res.truncated:  # last, after everything was written: one line, and a status scripts can tell apart
        print(f"companion: error: {path}: {res.truncated}", file=sys.stderr)
        return EXIT_TRUNCATED
    return 0
