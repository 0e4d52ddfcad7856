"""Command line: ``companion run`` (the service), ``companion camera`` (the camera worker) and
``companion experiment paper``."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from companion.extras import require
from companion.outdir import make_out_dir


class _Parser(argparse.ArgumentParser):
    """argparse that fails with one clear line (not the usage block) and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    from companion import __version__

    p = _Parser(prog="companion", description="Vision-aided GPS/INS companion for UAVs.")
    p.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    ex = sub.add_parser("experiment", help="reproduce an experiment")
    exs = ex.add_subparsers(dest="which", required=True, parser_class=_Parser)
    pe = exs.add_parser("paper", help="section 5 of the paper: level flight, 50 m, 11 m/s, 60 s")
    pe.add_argument("--out", type=Path, required=True, help="output directory")
    pe.add_argument("--no-vision", action="store_true", help="GPS/INS only (the paper's Fig. 6)")
    pe.add_argument("--vision-mode", choices=("window", "pair"), default="window",
                    help="window (default): the sliding window of camera clones; pair: the paper's one keyframe "
                    "pair at a time")  # fmt: skip
    pe.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    pe.add_argument("--runs", type=int, default=1, help="Monte Carlo runs (default 1)")
    pe.add_argument("--report", type=Path, default=None, metavar="DIR",
                    help="also write a self-contained HTML page of the run (metrics, figure) into DIR")  # fmt: skip
    _executor_options(pe, "runs")
    va = sub.add_parser("validate", help="validation on the real recordings (see `companion data where`)")
    vas = va.add_subparsers(dest="which", required=True, parser_class=_Parser)  # rtk here, euroc next to it
    # `validate rtk` owns its options (companion.analysis.validation.rtk.main): with '+' as its only prefix every
    # argument,
    # --help included, reaches it untouched, and building this parser imports nothing heavy.
    vr = vas.add_parser("rtk", help="GPS/INS on the rtklibexplorer car drive, ours and pyins side by side",
                        prefix_chars="+", add_help=False)  # fmt: skip
    vr.add_argument("rtk_args", nargs="*", help=argparse.SUPPRESS)
    ve = vas.add_parser("euroc", help="vision-aided INS on the EuRoC V1_01 real IMU, ours and pyins side by side",
                        prefix_chars="+", add_help=False)  # fmt: skip
    # companion.analysis.validation.euroc.main owns them
    ve.add_argument("euroc_args", nargs="*", help=argparse.SUPPRESS)
    da = sub.add_parser("data", help="the real recordings the validations use: where they are, fetch them")
    das = da.add_subparsers(dest="data_cmd", required=True, parser_class=_Parser)
    das.add_parser("where", help="where each dataset is found (COMPANION_DATA, ../shared/data, the cache)")
    df = das.add_parser("fetch", help="download the public originals, cut our subsets, check their SHA-256")
    df.add_argument("--dest", type=Path, default=None, help="folder to write into (default: the user cache)")
    df.add_argument("--mirror", default=None, metavar="URL",
                    help="fetch URL/<host>/<path> instead of each original (e.g. file:///srv/mirror)")  # fmt: skip
    df.add_argument("--only", action="append", default=None, metavar="NAME",
                    help="one dataset (euroc_v1_01, rtk_drive, mavlink), repeatable")  # fmt: skip
    df.add_argument("--keep", action="store_true", help="keep the downloaded originals in DEST/_downloads")
    rn = sub.add_parser("run", help="the service: MAVLink in, estimates out")
    rn.add_argument("--config", type=Path, default=None, help="TOML configuration (defaults built in)")
    rn.add_argument("--link", default=None, help="override link.url, e.g. udpin:127.0.0.1:14550")
    rn.add_argument("--baud", type=int, default=None, help="override link.baud for serial links")
    rn.add_argument(
        "--gcs", default=None, metavar="URL", help="ground-station endpoint, enables gcs (e.g. udpout:10.0.0.2:14550)"
    )
    rn.add_argument("--imu-message", default=None, help="override imu.message (auto, RAW_IMU, HIGHRES_IMU, ...)")
    _imu_profile_option(rn)
    rn.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    rn.add_argument("--health-file", default=None, help="write counters and rates as JSON here on exit")
    rn.add_argument("--zenoh-listen", action="append", default=None, help="override zenoh.listen (repeatable)")
    rn.add_argument("--zenoh-connect", action="append", default=None, help="override zenoh.connect (repeatable)")
    rn.add_argument("--no-zenoh", action="store_true", help="no camera tracks (GPS/INS only)")
    rn.add_argument("--record-dir", default=None, help="override recording.directory")
    rn.add_argument("--no-record", action="store_true", help="do not record (--foxglove still serves its channels)")
    _foxglove_option(rn)
    cm = sub.add_parser("camera", help="the camera worker: frames in, feature tracks out on Zenoh")
    cm.add_argument("--config", type=Path, default=None, help="TOML configuration (default: the simulator camera)")
    cm.add_argument(
        "--source", default=None, help="override source: v4l2:/dev/video0, gst:PIPELINE, FILE.mp4, dir:PATH, sim"
    )
    cm.add_argument("--vehicle", default=None, help="override vehicle (Zenoh keys companion/<vehicle>/...)")
    cm.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, repeatable (replaces zenoh.connect; default tcp/127.0.0.1:7447)",
    )
    cm.add_argument("--max-frames", type=int, default=None, help="stop after publishing this many frames")
    cm.add_argument("--fps", type=float, default=None, help="override fps: pacing of dir/file sources [frames/s]")
    cm.add_argument(
        "--wait-subscriber",
        type=float,
        default=None,
        metavar="SECONDS",
        help="override wait_subscriber_s: wait for a tracks subscriber before the first frame",
    )
    cm.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    rp = sub.add_parser(
        "replay",
        help="replay a .tlog, DataFlash .bin or our MCAP recording offline",
        description="Replays LOG through the live service's code, as fast as it can (or paced: --speed), and "
        "prints a summary. Exit status 0; 2 when the log is refused (unreadable or empty, no IMU or GPS "
        "messages, an IMU too slow for the filter: one line saying what was found, nothing written); 3 when the "
        "log is cut off (a power cut, an interrupted download, a killed recording): what precedes the cut is "
        "replayed and written, and a last line gives the byte where it is cut and how much was read. Several LOGs "
        "or a DIR replay a batch, one summary row each (--summary-csv, --summary-json; --jobs N local processes or "
        "--cluster on a Dask cluster): exit status 0 when every log replayed whole, 1 when a row is truncated, "
        "refused or failed.",
    )
    rp.add_argument("log", nargs="+", metavar="LOG",
                    help="the log file; several, or a DIR (its .tlog, .bin, .ulg, .mcap files), replay a batch: one "
                    "summary row each")  # fmt: skip
    rp.add_argument("--tracks", default=None, help="feature tracks from an MCAP recording")
    rp.add_argument("--config", type=Path, default=None, help="TOML configuration (MCAP: the recorded one)")
    rp.add_argument("--out", default=None, help="record the replay to this MCAP file")
    rp.add_argument(
        "--csv",
        default=None,
        help="write estimates as CSV: the columns of docs/design.md §5 first, then position/velocity σ, "
        "the biases and their σ",
    )
    rp.add_argument("--plot", default=None, help="write PNG figures into this directory")
    rp.add_argument("--report", default=None, metavar="DIR",
                    help="write a self-contained HTML report of the run (summary and figures) into DIR")  # fmt: skip
    rp.add_argument("--imu-message", default=None, help="tlog/MCAP: the IMU message (default from the config)")
    _imu_profile_option(rp)
    rp.add_argument(
        "--imu-instance",
        type=int,
        default=None,
        help="DataFlash: IMU instance (0 = IMU, 1 = IMU2, ...; default: the instances a log has at the same "
        "instants blended by their noise, else IMU); ULog: vehicle_imu instance (default 0)",
    )
    rp.add_argument("--allow-slow-imu", action="store_true", help="run a too-slow IMU anyway, labelled degraded")
    rp.add_argument(
        "--compare-after",
        type=float,
        default=60.0,
        help="compare with the log's reference this many s after the heading was known (convergence)",
    )
    rp.add_argument("--compare-until", type=float, default=float("inf"), help="... and up to this sensor time [s]")
    rp.add_argument("--quiet", action="store_true", help="no progress bar")
    _foxglove_option(rp)
    rp.add_argument("--speed", type=float, default=None, metavar="X",
                    help="pace the replay to X times the log's sensor time (default: as fast as it can; with "
                    "--foxglove: 1, real time; 0: as fast as it can)")  # fmt: skip
    bt = rp.add_argument_group("a batch (several LOGs or a DIR)")
    bt.add_argument("--summary-csv", default=None, metavar="FILE", help="write the batch's rows as CSV")
    bt.add_argument("--summary-json", default=None, metavar="FILE", help="write the batch's rows as JSON")
    _executor_options(bt, "logs")
    rc = sub.add_parser("recover", help="rewrite the readable part of a damaged MCAP recording")
    rc.add_argument("file")
    rc.add_argument("out", nargs="?", default=None, help="default: FILE with .recovered.mcap")
    _fleet_parsers(sub)
    isd = sub.add_parser("install-systemd", help="install the systemd units and /etc/companion/*.toml")
    isd.add_argument("--dest", default=None, metavar="DIR", help="install under DIR instead of / (staging, tests)")
    isd.add_argument("--dry-run", action="store_true", help="write nothing, show what would be written")
    isd.add_argument(
        "--executable", default=None, metavar="PATH", help="ExecStart= executable (default: this companion script)"
    )
    isd.add_argument(
        "--profile", default=None, metavar="NAME",
        help="IMU profile written into a new companion.toml: pixhawk (default), multirotor-vibration, paper, "
        "paper-raw-imu (companion/nav/imu_profiles.py); unknown: exit 2, nothing written",
    )  # fmt: skip
    return p


def _executor_options(p, what: str) -> None:
    """``--jobs N`` / ``--cluster ADDRESS``, the same for a replay batch and the Monte Carlo (Dask, [tools])."""
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help=f"the {what} on N local worker processes (a Dask LocalCluster; default 1: in this process)")
    p.add_argument("--cluster", default=None, metavar="tcp://HOST:8786",
                   help=f"the {what} on an existing Dask distributed cluster (the files at the same paths there)")


def _imu_profile_option(p: argparse.ArgumentParser) -> None:
    """``--imu-profile NAME``, the same for run and replay: as if the configuration said [filter.imu] profile."""
    from companion.nav.imu_profiles import PROFILES

    p.add_argument(
        "--imu-profile", default=None, choices=tuple(PROFILES), metavar="NAME",
        help=f"the IMU the filter assumes, as [filter.imu] profile ({', '.join(PROFILES)}); the file's explicit "
        "densities still override (MCAP: the recorded configuration)",
    )  # fmt: skip


def _foxglove_option(p: argparse.ArgumentParser) -> None:
    """``--foxglove [PORT]``, the same for run and replay: the recording's channels live on 127.0.0.1:PORT."""
    p.add_argument(
        "--foxglove",
        type=int,
        nargs="?",
        const=8765,
        default=None,
        metavar="PORT",
        help="serve the recording's channels live on a local Foxglove WebSocket, ws://127.0.0.1:PORT (default "
        "port 8765), whether or not a file is written",
    )


def _foxglove_port_usable(port: int) -> bool:
    """Whether 127.0.0.1:PORT can be listened on (checked up front, for run and replay alike); if not, one line on
    stderr saying why."""
    import socket

    why = None if 1 <= port <= 65535 else "a port is 1..65535"
    if why is None:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", port))
            except OSError as e:
                why = e.strerror or str(e)
    if why is not None:
        print(f"companion: error: --foxglove {port}: {why}", file=sys.stderr)
    return why is None


def _fleet_parsers(sub) -> None:
    """``companion router`` and ``companion fleet`` (companion/ground/fleet.py)."""
    ro = sub.add_parser("router", help="a ground-side Zenoh router for a fleet (router-mode session)")
    ro.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="endpoint to listen on, repeatable (default tcp/127.0.0.1:7447; on the ground e.g. "
                    "tcp/0.0.0.0:7447)")  # fmt: skip
    ro.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                    help="another router to connect to, repeatable")  # fmt: skip
    ro.add_argument("--status-interval", type=float, default=10.0, metavar="S",
                    help="log the connected sessions every S seconds (default 10)")  # fmt: skip
    ro.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    fl = sub.add_parser("fleet", help="live table of every vehicle's estimate and health over Zenoh")
    fl.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                    help="router (or one vehicle) to connect to, repeatable (default tcp/127.0.0.1:7447)")  # fmt: skip
    fl.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    fl.add_argument("--once", action="store_true",
                    help="listen for --duration (default 3 s), print one table and exit")  # fmt: skip
    fl.add_argument("--json", action="store_true", help="one JSON object per vehicle and refresh, one a line")
    fl.add_argument("--interval", type=float, default=1.0, metavar="S", help="refresh every S seconds (default 1)")
    fl.add_argument("--stale-after", type=float, default=3.0, metavar="S",
                    help="a vehicle silent this long is shown STALE (default 3)")  # fmt: skip
    fl.add_argument("--forget-after", type=float, default=300.0, metavar="S",
                    help="... and removed after this long (default 300)")  # fmt: skip
    fl.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def _numba_cache(state_directory: str) -> None:
    """The compiled per-sample kernel's cache under the state directory, so a restart loads it instead of compiling
    (seconds on a Pi). Before anything imports numba, which reads it once; an explicit setting wins."""
    os.environ.setdefault("NUMBA_CACHE_DIR", str(Path(state_directory) / "numba-cache"))


def _run(args: argparse.Namespace) -> int:
    import threading

    # A stop request during start-up (imports take a second or more on a Pi) is recorded, not raised: an exception
    # raised inside a C extension's import or the event loop's set-up turns into a traceback or a hang.
    early_stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: early_stop.set())
    from companion.onboard.config import ConfigError, load_config

    try:
        cfg = load_config(args.config, args.imu_profile)
    except ConfigError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    _numba_cache(cfg.state_directory)
    url = args.link or os.environ.get("COMPANION_LINK")
    if url:
        cfg.link.url = url
    if args.baud is not None:
        cfg.link.baud = args.baud
    gcs_url = args.gcs or os.environ.get("COMPANION_GCS")
    if gcs_url:
        cfg.gcs.url, cfg.gcs.enabled = gcs_url, True
    if args.zenoh_listen:
        cfg.zenoh.listen = args.zenoh_listen
    if args.zenoh_connect:
        cfg.zenoh.connect = args.zenoh_connect
    if args.no_zenoh:
        cfg.zenoh.enabled = False
    if args.record_dir:
        cfg.recording.directory = args.record_dir
    if args.no_record:
        cfg.recording.enabled = False
    if args.foxglove is not None:
        if not _foxglove_port_usable(args.foxglove):
            return 2
        cfg.recording.foxglove_port = args.foxglove
    if cfg.recording.foxglove_port > 0 and not cfg.recording.enabled:
        # The live view is the recorder's channels: keep the recorder, without its files.
        cfg.recording.enabled, cfg.recording.files = True, False
    try:
        from companion.onboard.config import validate

        validate(cfg)  # the overrides too
    except ConfigError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    if args.imu_message:
        from companion.adapters.mavlink_ingest import IMU_AUTO, IMU_MESSAGES

        if args.imu_message not in (IMU_AUTO, *IMU_MESSAGES):
            print(f"companion: error: --imu-message must be {IMU_AUTO} or one of {', '.join(IMU_MESSAGES)}",
                  file=sys.stderr)  # fmt: skip
            return 2
        cfg.imu.message = args.imu_message
    from companion.onboard.logsetup import setup_logging

    setup_logging(args.log_level)  # journald-friendly under systemd
    # The link first, the navigation core on a thread meanwhile (companion/onboard/early.py): the autopilot and
    # systemd hear from us while filterpy, scipy and the compiled kernel load.
    from companion.onboard.early import CoreLoader, EarlyLink, core_modules, open_first_link, wait_for_core
    from companion.onboard.gcs import make_ground_station

    if early_stop.is_set():
        return 0
    try:
        # The ground station first: its persisted parameters apply onto cfg before anything runs on it, and a port
        # in use is one line before anything else is logged.
        ground = make_ground_station(cfg)
        early = EarlyLink(cfg, open_first_link(cfg))
    except ValueError as e:
        print(f"companion: error: {e}", file=sys.stderr, flush=True)
        return 2
    if not wait_for_core(early, CoreLoader(core_modules(cfg)), early_stop):
        if early.conn is not None:
            early.conn.close()
        ground.close()
        return 0
    from companion.onboard.daemon import run_service

    return run_service(cfg, args.health_file, early_stop, early, ground)


def _camera(args: argparse.Namespace) -> int:
    import threading

    # Signals first: config loading imports OpenCV, and a SIGTERM in that second must still exit cleanly.
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.max_frames is not None and args.max_frames < 1:
        print("companion: error: --max-frames must be at least 1", file=sys.stderr)
        return 2
    from companion.camera.config import load_camera_config, validate
    from companion.onboard.tomlconf import ConfigError

    try:
        cfg = load_camera_config(args.config)
        for key in ("source", "vehicle", "fps"):
            if getattr(args, key) is not None:
                setattr(cfg, key, getattr(args, key))
        if args.wait_subscriber is not None:
            cfg.wait_subscriber_s = args.wait_subscriber
        if args.connect is not None:
            cfg.zenoh.connect = list(args.connect)
        validate(cfg)
    except ConfigError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
    from companion.onboard.logsetup import setup_logging

    setup_logging(args.log_level)  # journald-friendly under systemd
    from companion.camera.worker import run_worker

    return run_worker(cfg, args.max_frames, stop)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "run":
        return _run(args)
    if args.cmd == "replay":
        if args.foxglove is not None and not _foxglove_port_usable(args.foxglove):
            return 2
        from companion.onboard.config import default_state_directory

        _numba_cache(default_state_directory())
        from companion.record.replay_cli import run_replay

        return run_replay(args)
    if args.cmd == "recover":
        if not require("companion recover", "mcap"):
            return 2
        from companion.record.recover import run_recover

        return run_recover(args)
    if args.cmd in ("router", "fleet"):
        from companion.ground.fleet import run_fleet, run_router

        return run_router(args) if args.cmd == "router" else run_fleet(args)
    if args.cmd == "camera":
        return _camera(args)
    if args.cmd == "install-systemd":
        from companion.onboard.install_systemd import run_install_systemd

        return run_install_systemd(args)
    if args.cmd == "data":
        from companion.analysis.data.fetch import main as data_main

        return data_main(args)
    if args.cmd == "validate" and not require(f"companion validate {args.which}", "matplotlib"):
        return 2
    if args.cmd == "validate" and args.which == "rtk":
        from companion.analysis.validation.rtk import main as validate_rtk

        return validate_rtk(args.rtk_args)
    if args.cmd == "validate" and args.which == "euroc":
        from companion.analysis.validation.euroc import main as validate_euroc

        return validate_euroc(args.euroc_args)
    if args.cmd == "experiment" and args.which == "paper":
        if args.runs < 1:
            print("companion: error: --runs must be at least 1", file=sys.stderr)
            return 2
        if not require("companion experiment", *(["matplotlib", "tqdm"] if args.runs > 1 else ["matplotlib"])):
            return 2
        if not make_out_dir(args.out):
            return 2
        from companion.analysis.experiment import print_summary, run_experiment, write_report

        if args.jobs < 1:
            print("companion: error: --jobs must be at least 1", file=sys.stderr)
            return 2
        if (args.jobs > 1 or args.cluster) and not require("--jobs / --cluster", "distributed"):
            return 2
        try:
            m = run_experiment(args.out, vision=not args.no_vision, seed=args.seed, runs=args.runs, jobs=args.jobs,
                               cluster=args.cluster, vision_mode=args.vision_mode)  # fmt: skip
        except OSError as e:  # companion.analysis.parallel.ClusterError: no scheduler to run on
            print(f"companion: error: {e}", file=sys.stderr)
            return 2
        print_summary(m)
        fig = "fig6.png" if args.no_vision else "fig7.png"
        print(f"wrote {args.out / 'metrics.json'}, {args.out / 'errors.csv'}, {args.out / fig}")
        if args.report is not None:
            print(f"wrote {write_report(args.report, m, args.out)}")
        return 0
    return 2


def _stop_early(signum, frame) -> None:
    raise KeyboardInterrupt


def _main_entry() -> int:
    # Our linear algebra is on 15×21 matrices: OpenBLAS worker threads only add synchronisation (and spin on the
    # other core of a Pi-class computer). Set before numpy loads; an explicit setting in the environment wins.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    # Until a command installs its own handlers (the service's event loop does), SIGTERM and SIGINT stop cleanly:
    # exit 0, no traceback. SIGINT explicitly too: a process started with SIGINT ignored (a background job of a
    # non-interactive shell, some test runners' workers) inherits SIG_IGN, and Python then installs no handler, so a
    # paced `companion replay` ignored Ctrl-C / SIGINT.
    signal.signal(signal.SIGTERM, _stop_early)
    signal.signal(signal.SIGINT, _stop_early)
    try:
        return main()
    except BrokenPipeError:  # e.g. `companion replay ... | head`: the reader left; not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:  # a stop request before the service's own handlers were installed
        return 0


if __name__ == "__main__":
    sys.exit(_main_entry())
