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

This module is the driver (:class:`Replayer`: every format's inputs into the service); the formats' readers are
:mod:`companion.record.replay_logs`, the refusals :mod:`companion.record.replay_checks`, the CSV and summary
:mod:`companion.record.replay_summary`, the command :mod:`companion.record.replay_cli`, a batch of logs
:mod:`companion.record.replay_batch`.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import json
import math
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

from companion.adapters import ulog_ingest
from companion.adapters.mavlink_dialect import mavlink
from companion.adapters.mavlink_ingest import imu_time_s
from companion.extras import missing, need
from companion.onboard.config import ServiceConfig, config_from_dict
from companion.record.recover import same_file
from companion.record.replay_checks import check_usable
from companion.record.replay_logs import (
    DATAFLASH_MAGIC,
    MCAP_MAGIC,
    REPLAY_REFERENCES,
    ULOG_MAGIC,
    Rate,
    ReplayError,
    ReplayResult,
    add_cut,
    dataflash_cut,
    dataflash_messages,
    detect_kind,
    raw_frames,
    read_mcap,
    skipped_ids,
    timed_tracks,
    tlog_messages,
    ulog_cut,
)
from companion.record.replay_summary import (
    CSV_COLUMNS,
    DESIGN_CSV_COLUMNS,
    reference_difference,
    summary_lines,
    write_csv,
)

# The names the replay's users import from here (the command, tests, benches)
__all__ = [
    "CSV_COLUMNS", "DATAFLASH_MAGIC", "DESIGN_CSV_COLUMNS", "EXIT_REFUSED", "EXIT_TRUNCATED", "MCAP_MAGIC",
    "ULOG_MAGIC", "Rate", "ReplayError", "ReplayResult", "Replayer", "detect_kind", "reference_difference",
    "summary_lines", "write_csv",
]  # fmt: skip
EXIT_REFUSED = 2  # unreadable, empty, no IMU, no GPS, IMU too slow: nothing written
EXIT_TRUNCATED = 3  # the log is cut off: its readable part was replayed (summary, CSV, plots written)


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


class _NoBar:
    """A progress bar that shows nothing (--quiet, or tqdm not installed)."""

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def update(self, n: int = 1) -> None:
        return None


def _is_tty(stream) -> bool:
    """Whether ``stream`` is a terminal (a closed or replaced stream is not)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Replayer:
    """Feeds a log into a :class:`companion.onboard.service.CompanionService` and collects what it produced."""

    def __init__(self, cfg: ServiceConfig, allow_slow_imu: bool = False, progress: bool = True,
                 out_mcap: Path | None = None, imu_instance: int | None = None, config_given: bool = False,
                 foxglove_port: int = 0, speed: float = 0.0) -> None:  # fmt: skip
        self.cfg = cfg
        self.allow_slow_imu = allow_slow_imu
        self.progress = progress
        self.out_mcap = out_mcap
        # None: a DataFlash log's IMU instances blended where it has several (DataflashImuBlend), else the first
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
            from companion.onboard.recording import Recorder, RecordingConfig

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
        # The service's imports are start-up, not on the clock; filterpy's Kalman filter is imported at the first
        # update, in the loop (companion/nav/covariance.py), and so is on it.
        import companion.onboard.service  # noqa: F401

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
            check_usable(path, res, self.cfg, self.imu_instance, self.allow_slow_imu)
        except ReplayError:
            if self.out_mcap is not None:
                self.out_mcap.unlink(missing_ok=True)  # a refused log writes nothing
            raise
        return res

    def _paced(self, items: Iterable, res: ReplayResult) -> Iterable:
        """``items`` as they are, or (``--speed``) released no faster than the log's sensor time allows."""
        return items if self.speed <= 0 else _pace(items, res.imu, self.speed)

    def _bar(self, total: int, unit: str):
        # tqdm is the [tools] extra's: without it, no bar. Only a terminal gets one: into a file or a pipe its
        # carriage-return updates are noise before the lines that matter.
        if not self.progress or missing("tqdm") or not _is_tty(sys.stderr):
            return _NoBar()
        from tqdm import tqdm

        return tqdm(total=total, unit=unit, unit_scale=True, disable=not self.progress, leave=False, file=sys.stderr)

    # -- MCAP (ours) -----------------------------------------------------------------------------------
    def _run_mcap(self, path: Path, res: ReplayResult, tracks: Path | None) -> None:
        from companion.onboard.gcs import GroundStation
        from companion.onboard.recording import TOPIC_CONTROL_IN, TOPIC_MAVLINK_IN, TOPIC_TRACKS_IN

        read = read_mcap(path, (TOPIC_MAVLINK_IN, TOPIC_TRACKS_IN, TOPIC_CONTROL_IN))
        add_cut(res, read.truncated)
        cfg = self.cfg
        if "config" in read.metadata and not self.config_given:
            try:
                cfg = config_from_dict(_config_table(json.loads(read.metadata["config"])))
            except ValueError as e:  # ConfigError, JSONDecodeError: e.g. a recording by another version
                raise ReplayError(f"{path}: its recorded configuration is not usable ({e}); --config FILE replays "
                                  "it with another") from None  # fmt: skip
        frames = [(r.seq, r.link, r.data, r.recv_mono_ns * 1e-9) for r in raw_frames(read.messages, res)]
        frames.sort(key=lambda x: x[0])
        extra = timed_tracks(self._tracks_from_mcap(tracks, res)) if tracks is not None else []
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
        from companion.onboard.recording import TOPIC_TRACKS_IN

        read = read_mcap(path, (TOPIC_TRACKS_IN,))
        if read.truncated:
            add_cut(res, f"--tracks {path}: {read.truncated}")
        return [r.data for r in raw_frames(read.messages, res)]

    # -- tlog ------------------------------------------------------------------------------------------
    def _run_tlog(self, path: Path, res: ReplayResult, tracks: Path | None) -> None:
        try:
            data = path.read_bytes()
        except OSError as e:
            raise ReplayError(f"{path}: cannot read: {e.strerror}") from None
        track_payloads = timed_tracks(self._tracks_from_mcap(tracks, res)) if tracks is not None else []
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
            for pos, msg in self._paced(tlog_messages(data, res, skip), res):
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

        from companion.adapters.dataflash_ingest import (
            IMU_TYPES,
            DataflashImu,
            DataflashImuBlend,
            boot_time_s,
            dataflash_gps,
            gps_time_s,
        )

        try:
            with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
                conn = DFReader_binary(str(path))  # its indexer's complaints would break the one-line rule
        except Exception as e:
            raise ReplayError(f"{path}: cannot read as a DataFlash log ({type(e).__name__}: {e})") from None
        # The index covers the whole file: every message type and count, and where the last record ends.
        names = getattr(conn, "id_to_name", {})
        counts = getattr(conn, "counts", None) or []
        res.inputs.update({names.get(i, f"type {i}"): n for i, n in enumerate(counts) if n > 0})
        add_cut(res, dataflash_cut(conn))
        svc = self._service(self.cfg, res)
        present = tuple(t for t in IMU_TYPES if res.inputs[t] > 0)  # newer logs: every instance in IMU
        imu: DataflashImu | DataflashImuBlend
        if self.imu_instance is None and len(present) > 1:
            imu = DataflashImuBlend(present, nominal_rate_hz=50.0)
            res.imu_blend = present
        else:
            imu = DataflashImu(self.imu_instance or 0, nominal_rate_hz=50.0)
        self._accepts = imu.accepts
        types = ["IMU", "IMU2", "IMU3", "GPS", "ATT", "AHR2", "PARM"]
        trim = {"AHRS_TRIM_X": 0.0, "AHRS_TRIM_Y": 0.0}
        imu_add, gps_add = res.imu.add, res.gps.add
        with self._bar(sum(res.inputs[t] for t in types), "msg") as bar:
            for msg in self._paced(dataflash_messages(conn, res, types), res):
                mtype = msg.get_type()
                bar.update()
                if imu.accepts(msg):
                    got = imu.convert(msg)
                    if got is None:  # a blend waiting for the instant's other instances
                        continue
                    if got.sample is not None:
                        imu_add(got.sample.time_s)
                    svc.take("imu", got)
                elif mtype == "GPS":
                    t = gps_time_s(msg, self.cfg.gps.epoch_delay_s)
                    if t is not None:
                        gps_add(t)
                    svc.take("gps", dataflash_gps(msg, self.cfg.gps.epoch_delay_s))
                elif mtype in ("ATT", "AHR2"):
                    t = boot_time_s(msg)
                    if t is not None:
                        r, p, y = (math.radians(float(v)) for v in (msg.Roll, msg.Pitch, msg.Yaw))
                        # EKF1 reports euler − trim and DCM rotates by it; to first order in the trim (≈1°) the
                        # same: adding it back gives the IMU frame's attitude
                        r, p = r + trim["AHRS_TRIM_X"], p + trim["AHRS_TRIM_Y"]
                        res.reference.setdefault(f"autopilot {mtype}", []).append((t, r, p, y))
                elif mtype == "PARM":
                    name, value = getattr(msg, "Name", ""), getattr(msg, "Value", None)
                    if name in trim and isinstance(value, int | float) and math.isfinite(value) and abs(value) < 0.2:
                        trim[name] = float(value)
                        res.reference_trim_rad = (trim["AHRS_TRIM_X"], trim["AHRS_TRIM_Y"])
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
        add_cut(res, ulog_cut(data))
        if log.file_corruption:
            res.bad["ulog_corruption"] += 1  # pyulog skipped bytes to the next sync marker
        topics = {}
        for d in log.data_list:
            topics[(d.name, d.multi_id)] = d.data
            res.inputs[d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"] += len(d.data["timestamp"])
        imu_topic = next((t for t in u.IMU_TOPICS if (t, self.imu_instance or 0) in topics), None)
        if imu_topic is None:
            for (name, inst), d in topics.items():
                if name in u.IMU_TOPICS:
                    res.imu_other_instances[inst] += len(d["timestamp"])
        gps_topic = next((t for t in u.GPS_TOPICS if (t, 0) in topics), None)
        svc = self._service(self.cfg, res)
        try:
            imu = [] if imu_topic is None else u.imu_samples(imu_topic, topics[(imu_topic, self.imu_instance or 0)])
            imu_events = ((r.sample.time_s if r.sample is not None else -math.inf, 0, r) for r in imu)
            gps = [] if gps_topic is None else u.gps_fixes(topics[(gps_topic, 0)], self.cfg.gps.epoch_delay_s)
            gps_events = ((pub, 1, r) for pub, r in gps)
            if (u.ATTITUDE_TOPIC, 0) in topics:
                att = res.reference.setdefault(f"autopilot {u.ATTITUDE_TOPIC}", [])
                att.extend(u.attitude_euler(topics[(u.ATTITUDE_TOPIC, 0)]))
        except (KeyError, ValueError) as e:  # a topic without the fields of any PX4 version we know
            raise ReplayError(f"{path}: a ULog topic lacks the fields needed ({type(e).__name__}: {e})") from None
        imu_add, gps_add = res.imu.add, res.gps.add
        total = sum(res.inputs[t] for t in (imu_topic, gps_topic) if t is not None)
        with self._bar(total, "msg") as bar:
            # GPS by its publication time: when the fix was there to be used live
            for pub, kind, got in self._paced(heapq.merge(imu_events, gps_events, key=lambda e: e[:2]), res):
                bar.update()
                if kind == 0:
                    if got.sample is not None:
                        imu_add(got.sample.time_s)
                    svc.take("imu", got)
                else:
                    if got.reason != "malformed":
                        gps_add(pub - self.cfg.gps.epoch_delay_s)
                    svc.take("gps", got)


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


def _last_t(svc) -> float:
    f = svc.nav.filter
    return f.time_s if f is not None else math.nan


def _config_table(d: dict) -> dict:
    """The recorded (asdict) configuration back into a TOML-like table: tuples and arrays as lists."""
    return json.loads(json.dumps(d))
