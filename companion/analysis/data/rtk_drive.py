"""The rtklibexplorer car drive: MEMS IMU CSV with its RTKLIB time-tag file, and the RTKLIB ``.pos`` solution.

IMU CSV columns: ax, ay, az [g], gx, gy, gz [deg/s], tick [ms since IMU power-up]. The time-tag file maps the
recording to GPS time: a 60-byte text header, uint32 (unused here), uint32 start time [s, GPST as a Unix-style
count], float64 fraction [s], then (uint32 tick [ms], uint32 file position) records. GPST of a sample is
start + fraction + (tick − first tick)/1000, stretched so the first and last samples span the tag file's span.
The ``.pos`` velocity is north, east and **up**; it is returned as NED here (down = −up).
"""

from __future__ import annotations

import calendar
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.nav.earth import G0_MPS2

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ImuLog:
    t_gpst_s: Array  # (N,) GPS time as a Unix-style count [s]
    accel_mps2: Array  # (N, 3) sensor axes
    gyro_rps: Array  # (N, 3)


@dataclass(frozen=True)
class PosLog:
    t_gpst_s: Array  # (N,)
    lat_rad: Array
    lon_rad: Array
    h_m: Array  # ellipsoidal height
    q: NDArray[np.int64]  # 1 fixed, 2 float, ...
    sd_ned_m: Array  # (N, 3) σ north, east, down
    vel_ned_mps: Array  # (N, 3) (from north, east, up)
    sd_vel_ned_mps: Array  # (N, 3)


def read_time_tag(path: Path) -> tuple[float, NDArray[np.int64]]:
    """(start GPST [s], tick records [ms]) of an RTKLIB ``.tag`` file."""
    data = Path(path).read_bytes()
    if len(data) < 76 or not data.startswith(b"TIMETAG"):
        raise ValueError(f"{path}: not an RTKLIB time-tag file")
    _unused, start = struct.unpack_from("<II", data, 60)
    (frac,) = struct.unpack_from("<d", data, 68)
    recs = np.frombuffer(data, dtype="<u4", offset=76).reshape(-1, 2)
    return start + frac, recs[:, 0].astype(np.int64)


def load_imu(csv_path: Path, tag_path: Path | None = None) -> ImuLog:
    csv_path = Path(csv_path)
    tag_path = Path(tag_path) if tag_path else csv_path.with_suffix(csv_path.suffix + ".tag")
    with csv_path.open() as f:
        first = f.readline()
    try:  # the data README speaks of one header line; this copy of the file starts with data
        [float(x) for x in first.split(",")]
        skip = 0
    except ValueError:
        skip = 1
    raw = np.loadtxt(csv_path, delimiter=",", skiprows=skip)
    start, tag_ticks = read_time_tag(tag_path)
    tick = raw[:, 6]
    span_tag = (tag_ticks[-1] - tag_ticks[0]) / 1000.0
    span_csv = (tick[-1] - tick[0]) / 1000.0
    t = start + (tick - tick[0]) / 1000.0 * (span_tag / span_csv)
    return ImuLog(t, raw[:, 0:3] * G0_MPS2, np.radians(raw[:, 3:6]))


def _gpst(date: str, clock: str) -> float:
    y, mo, d = (int(x) for x in date.split("/"))
    hh, mm, ss = clock.split(":")
    return calendar.timegm((y, mo, d, int(hh), int(mm), 0)) + float(ss)


def load_pos(path: Path) -> PosLog:
    rows = []
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("%"):
            continue
        f = line.split()
        rows.append([_gpst(f[0], f[1]), *map(float, f[2:])])
    a = np.array(rows)
    # columns after time: lat lon h Q ns sdn sde sdu sdne sdeu sdun age ratio vn ve vu sdvn sdve sdvu ...
    vel = np.column_stack([a[:, 14], a[:, 15], -a[:, 16]])
    return PosLog(
        a[:, 0], np.radians(a[:, 1]), np.radians(a[:, 2]), a[:, 3], a[:, 4].astype(np.int64),
        a[:, 6:9], vel, a[:, 17:20],
    )  # fmt: skip
