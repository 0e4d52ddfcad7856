"""Service configuration: TOML onto dataclasses, validated (unknown keys, wrong types and ranges name the key)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.adapters.mavlink_ingest import IMU_AUTO, IMU_MESSAGES
from companion.nav.config import VISION_MODES, FilterConfig, apply_imu_profile
from companion.nav.imu_profiles import DEFAULT_PROFILE, PROFILES
from companion.onboard.config_schema import problem
from companion.onboard.gcs_config import DiagnosticsConfig, GcsConfig, SigningConfig
from companion.onboard.gcs_config import validate as validate_gcs
from companion.onboard.tomlconf import ConfigError, apply_table, read_toml


@dataclass
class LinkConfig:
    url: str = "udpin:127.0.0.1:14550"  # pymavlink spelling: udpin:, udpout:, tcp:, tcpin:, or a serial device
    baud: int = 921600  # serial only [bit/s]
    # SO_RCVBUF asked for on UDP links; the kernel caps it at net.core.rmem_max (a warning) [bytes]; 0: its default
    udp_rcvbuf_bytes: int = 4 * 1024 * 1024


@dataclass
class ImuInputConfig:
    # "auto" (the autopilot's HEARTBEAT: PX4 → HIGHRES_IMU, others → RAW_IMU; then what arrives) or one of
    # RAW_IMU | SCALED_IMU | SCALED_IMU2 | SCALED_IMU3 | HIGHRES_IMU, which is then used whatever arrives
    message: str = "auto"
    instance: int = 0
    rate_hz: float = 100.0  # requested with SET_MESSAGE_INTERVAL
    min_rate_hz: float = 40.0  # warn below this
    timeout_s: float = 1.0  # no IMU sample for this long: "no IMU" (HEARTBEAT STANDBY, STATUS/STATUSTEXT say so) [s]


@dataclass
class GpsInputConfig:
    rate_hz: float = 5.0  # requested GPS_RAW_INT rate
    epoch_delay_s: float = 0.2  # for fixes stamped in UNIX time: assumed age at arrival [s]
    # for fixes stamped in boot time: their age at the stamp, the receiver's latency (ArduPilot stamps a fix when
    # its driver receives it: GPS1_DELAY_MS; PX4: EKF2_GPS_DELAY); 0 for a stamp at the measurement [s]
    delay_s: float = 0.0


@dataclass
class ZenohSettings:
    """Zenoh per docs/design.md §5: peer mode, explicit endpoints, multicast scouting off."""

    mode: str = "peer"
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])  # workers connect here
    connect: list[str] = field(default_factory=list)  # e.g. a fleet router
    multicast_scouting: bool = False
    # Zenoh's shared-memory transport (on by default in Zenoh 1.x): off, or the first track message of 3 KiB or
    # more from a peer on this host maps that peer's 16 MiB pool into the service (companion/adapters/zenoh_io.py)
    shared_memory: bool = False
    enabled: bool = True  # off: no camera tracks (GPS/INS only)


@dataclass
class FleetConfig:
    """What the companion publishes for the ground on its Zenoh session (companion/ground/fleet.py)."""

    enabled: bool = True  # needs zenoh.enabled; reach a ground router with zenoh.connect
    estimate_hz: float = 2.0  # companion/<vehicle>/nav/estimate rate [Hz], 0 < rate ≤ 20
    health_hz: float = 1.0  # companion/<vehicle>/health rate [Hz], 0 < rate ≤ 20


@dataclass
class OutputConfig:
    attitude_hz: float = 50.0
    vision_position_hz: float = 30.0  # VISION_POSITION_ESTIMATE and VISION_SPEED_ESTIMATE
    odometry: bool = False
    heartbeat_hz: float = 1.0
    # VISION_POSITION_ESTIMATE, VISION_SPEED_ESTIMATE and ODOMETRY are held while the heading is unknown (tilt
    # only) or its 1σ is at or above this [deg]: an EKF taking yaw from us (EK3_SRC1_YAW = 6) never gets a wrong one
    max_heading_sd_deg: float = 15.0
    component_id: int = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY


@dataclass
class RecordingConfig:
    """``[recording]``: the MCAP recorder (companion/onboard/recording.py); here so reading a TOML loads no foxglove."""

    enabled: bool = True
    directory: str = "recordings"  # relative: under state_directory (systemd: the StateDirectory)
    max_file_mb: float = 256.0  # rotate when a file reaches this size [MiB]
    max_file_s: float = 600.0  # ... or this age [s]
    budget_mb: float = 2048.0  # delete the oldest recordings beyond this total [MiB]
    flush_interval_s: float = 1.0  # crash safety: at most this much is lost on SIGKILL [s]
    foxglove_port: int = 0  # > 0: serve the same channels on a local Foxglove WebSocket (127.0.0.1)
    files: bool = True  # False: no MCAP files, only the live view (companion run --no-record --foxglove)


def _service_filter() -> FilterConfig:
    """A Pixhawk-class IMU (the ``pixhawk`` profile, companion/nav/imu_profiles.py), as in config/companion.toml."""
    f = apply_imu_profile(FilterConfig(), DEFAULT_PROFILE)
    # For receivers that report no accuracy (DataFlash logs, old GPS_RAW_INT): a real u-blox, not the paper.
    f.gps.sigma_pos_ne_m = 2.5
    f.gps.sigma_pos_d_m = 5.0
    f.gps.sigma_vel_mps = 0.3
    # A receiver's latency is known to about 0.1 s unless measured: ArduPilot assumes 0.2-0.22 s for a u-blox, the
    # real ArduCopter log's GPS velocities fit the IMU best 0.28-0.30 s late (docs/results.md).
    f.gps.time_sd_s = 0.1
    return f


@dataclass
class ServiceConfig:
    vehicle: str = "uav1"
    link: LinkConfig = field(default_factory=LinkConfig)
    imu: ImuInputConfig = field(default_factory=ImuInputConfig)
    gps: GpsInputConfig = field(default_factory=GpsInputConfig)
    outputs: OutputConfig = field(default_factory=OutputConfig)
    filter: FilterConfig = field(default_factory=_service_filter)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    fleet: FleetConfig = field(default_factory=FleetConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    gcs: GcsConfig = field(default_factory=GcsConfig)  # ground-station endpoint (companion/onboard/gcs.py)
    signing: SigningConfig = field(default_factory=SigningConfig)  # MAVLink 2 signing
    diagnostics: DiagnosticsConfig = field(default_factory=DiagnosticsConfig)  # NAMED_VALUE_FLOAT, STATUSTEXT
    # Persistent state (recordings, persisted parameters): "" = $STATE_DIRECTORY (systemd's StateDirectory=,
    # /var/lib/companion) when set, else the per-user data folder ($XDG_DATA_HOME/companion, by default
    # ~/.local/share/companion), never the working directory. load_config resolves it (see resolve_directories).
    state_directory: str = ""
    # Where the camera worker learns autopilot time: e.g. /run/companion/time_offset.json; "" = off, or
    # $RUNTIME_DIRECTORY/time_offset.json when systemd set $RUNTIME_DIRECTORY (RuntimeDirectory=companion).
    time_offset_file: str = ""
    max_track_age_s: float = 2.0  # track frames stamped further than this from IMU time are dropped
    # A track message with more tracks is dropped unread (tracks.too_many): it would hold the loop for seconds.
    max_tracks: int = 1000
    request_interval_s: float = 5.0  # how often message rates and the origin are (re-)requested
    summary_interval_s: float = 5.0


def leaves(obj: object, path: str = "") -> list[tuple[str, Any]]:
    """Every number, tuple and array setting below ``obj``, by its dotted key."""
    out: list[tuple[str, Any]] = []
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        v = getattr(obj, f.name)
        key = f"{path}.{f.name}" if path else f.name
        if dataclasses.is_dataclass(v):
            out += leaves(v, key)
        elif isinstance(v, int | float | tuple | np.ndarray) and not isinstance(v, bool):
            out.append((key, v))
    return out


def validate_schema(cfg: ServiceConfig) -> None:
    """Each number against companion/onboard/config_schema.py (the ranges the parameter protocol uses too), then what
    one key's range cannot say."""
    for key, v in leaves(cfg):
        why = problem(key, v)
        if why is not None:
            raise ConfigError(why)
    if not (cfg.link.udp_rcvbuf_bytes == 0 or cfg.link.udp_rcvbuf_bytes >= 4096):
        raise ConfigError(f"'link.udp_rcvbuf_bytes' must be 0 or 4096..2147483647 (got {cfg.link.udp_rcvbuf_bytes})")
    # A gap threshold within one IMU period makes every sample a gap: the strapdown history is dropped each time.
    if not cfg.filter.max_imu_gap_s > 1.0 / cfg.imu.rate_hz:
        raise ConfigError(
            f"'filter.max_imu_gap_s' must be longer than one IMU period, 1/'imu.rate_hz' = {1.0 / cfg.imu.rate_hz:g} s"
            f" (got {cfg.filter.max_imu_gap_s:g})"
        )
    if cfg.max_tracks < cfg.filter.vision.min_tracks:
        raise ConfigError(
            f"'max_tracks' ({cfg.max_tracks}) must not be below 'filter.vision.min_tracks' "
            f"({cfg.filter.vision.min_tracks}): no track message could be fused"
        )


def validate(cfg: ServiceConfig) -> None:
    """Everything a configuration must satisfy (ranges, endpoints, IMU message, ground-station tables); raises
    :class:`ConfigError` naming the key."""
    validate_schema(cfg)
    if cfg.filter.imu.profile not in PROFILES:
        raise ConfigError(f"'filter.imu.profile' must be one of {', '.join(PROFILES)} (got {cfg.filter.imu.profile!r})")
    for key in ("listen", "connect"):
        for ep in getattr(cfg.zenoh, key):
            if not re.fullmatch(r"[a-z0-9]+/[^\s]+", ep):
                raise ConfigError(f"'zenoh.{key}' endpoint {ep!r} must look like tcp/127.0.0.1:7447")
    if cfg.filter.vision.mode not in VISION_MODES:
        modes = ", ".join(VISION_MODES)
        raise ConfigError(f"'filter.vision.mode' must be one of {modes} (got {cfg.filter.vision.mode!r})")
    if cfg.imu.message not in (IMU_AUTO, *IMU_MESSAGES):
        raise ConfigError(
            f"'imu.message' must be {IMU_AUTO} or one of {', '.join(IMU_MESSAGES)} (got {cfg.imu.message!r})"
        )
    validate_gcs(cfg)


def apply_imu_profile_key(cfg: ServiceConfig, table: dict[str, Any]) -> None:
    """``[filter.imu] profile``, if the table has one, onto ``cfg`` before the table's other keys, so that explicit
    densities in the same table override single values of the profile whatever their order."""
    imu = table.get("filter", {}).get("imu", {}) if isinstance(table.get("filter"), dict) else {}
    if not isinstance(imu, dict) or "profile" not in imu:
        return
    name = imu["profile"]
    if not isinstance(name, str) or name not in PROFILES:
        raise ConfigError(f"'filter.imu.profile' must be one of {', '.join(PROFILES)} (got {name!r})")
    apply_imu_profile(cfg.filter, name)


def config_from_dict(table: dict[str, Any]) -> ServiceConfig:
    """A configuration from a plain table (e.g. the one stored in a recording), validated like a file."""
    cfg = ServiceConfig()
    apply_imu_profile_key(cfg, table)
    apply_table(cfg, table, "")
    validate(cfg)
    return cfg


def load_config(path: Path | None, imu_profile: str | None = None) -> ServiceConfig:
    """Defaults, overlaid with the TOML file when given. ``imu_profile``: as if the file's ``[filter.imu]`` said
    ``profile = NAME`` (its explicit densities still override). Raises :class:`ConfigError` naming the key."""
    cfg = ServiceConfig()
    table: dict[str, Any] = {}
    if path is not None:
        table = read_toml(path)
    if imu_profile is not None:
        imu = table.setdefault("filter", {}).setdefault("imu", {}) if isinstance(table.get("filter", {}), dict) else {}
        if isinstance(imu, dict):
            imu["profile"] = imu_profile
    apply_imu_profile_key(cfg, table)
    apply_table(cfg, table, "")
    resolve_directories(cfg)
    validate(cfg)
    return cfg


def user_data_directory(environ: Mapping[str, str]) -> str:
    """The per-user data folder: ``$XDG_DATA_HOME/companion`` (an absolute one, as the XDG spec requires), else
    ``~/.local/share/companion``."""
    xdg = environ.get("XDG_DATA_HOME", "")
    if xdg and Path(xdg).is_absolute():
        return str(Path(xdg) / "companion")
    home = environ.get("HOME") or str(Path.home())
    return str(Path(home) / ".local" / "share" / "companion")


def default_state_directory(environ: Mapping[str, str] | None = None) -> str:
    """What ``state_directory = ""`` means: ``$STATE_DIRECTORY`` (its first entry), else
    :func:`user_data_directory`."""
    env = os.environ if environ is None else environ
    return env.get("STATE_DIRECTORY", "").split(":")[0] or user_data_directory(env)


def resolve_directories(cfg: ServiceConfig, environ: Mapping[str, str] | None = None) -> None:
    """Resolve the systemd-dependent paths in place: ``state_directory`` "" → ``$STATE_DIRECTORY`` (first entry)
    or the per-user data folder (:func:`user_data_directory`), never the working directory, where a daemon run
    by hand would scatter parameters and recordings; a relative ``recording.directory`` → under
    ``state_directory``; ``time_offset_file`` "" → ``$RUNTIME_DIRECTORY/time_offset.json`` when that is set.
    Explicit values (the file, the command line) are not touched. Nothing is created here: the recorder and
    the parameter store make their directories when they first write."""
    env = os.environ if environ is None else environ
    if not cfg.state_directory:
        cfg.state_directory = default_state_directory(env)
    if not Path(cfg.recording.directory).is_absolute():
        cfg.recording.directory = str(Path(cfg.state_directory) / cfg.recording.directory)
    runtime = env.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if not cfg.time_offset_file and runtime:
        cfg.time_offset_file = str(Path(runtime) / "time_offset.json")


def as_json(cfg: ServiceConfig) -> str:
    """The resolved configuration as one JSON line, for logging once at start."""
    return json.dumps(dataclasses.asdict(cfg), default=lambda o: o.tolist() if isinstance(o, np.ndarray) else str(o))
