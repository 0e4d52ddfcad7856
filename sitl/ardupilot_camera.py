"""A camera for ArduPilot SITL, which has none: ideal feature tracks of a landmark field, drawn from the SITL's truth
pose (SIM_STATE) with the simulator's camera model (:class:`sitl.sensors.CameraSim`), published on Zenoh as
``companion-sitl --camera tracks`` publishes them. Runs as its own process on a SITL serial port of its own.

Timing: SIM_STATE has no timestamp; it leaves in the same stream bucket as the autopilot's ATTITUDE just before it
(both asked for at one interval), so a frame drawn from a SIM_STATE is stamped with that ATTITUDE's ``time_boot_ms``
(the autopilot boot clock, the clock of RAW_IMU). Frames are taken at the first such pair on or after each epoch
j/rate, so they are stamped on the 5 ms (plane, 200 Hz loop) or 2.5 ms (copter, 400 Hz) grid of the autopilot.

python -m sitl.ardupilot_camera --port 5783 --zenoh-connect tcp/127.0.0.1:7447 [--rate 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from collections.abc import Sequence

import numpy as np

from companion.adapters import tracks_codec
from companion.adapters.zenoh_io import tracks_key

from . import geo
from .camera_stream import SOURCE_IDEAL, open_zenoh
from .scenarios import make_scenario
from .sensors import CameraSim
from .trajectory import TruthSamples

PAIR_INTERVAL_US = 20_000  # ATTITUDE + SIM_STATE asked at 50 Hz on this link


def landmark_field(
    home: Sequence[float],
    rng: np.random.Generator,
    half_width_m: float = 1500.0,
    spacing_m: float = 30.0,
    heights_agl_m: Sequence[float] = tuple(range(2, 103, 10)),
) -> np.ndarray:
    """Posts on a square grid around ``home`` (lat, lon [deg], ground alt [m]), each with points at
    ``heights_agl_m`` above the ground, jittered ±1 m per axis: (M, 3) ECEF. The grid is offset by half a spacing
    so that no post stands at home (where a copter takes off)."""
    g = np.arange(-half_width_m, half_width_m + 1e-9, spacing_m) + 0.5 * spacing_m
    n, e, h = np.meshgrid(g, g, np.asarray(heights_agl_m, float), indexing="ij")
    dr = np.stack([n.ravel(), e.ravel(), -h.ravel()], axis=-1) + rng.uniform(-1.0, 1.0, (n.size, 3))
    lat0, lon0 = math.radians(home[0]), math.radians(home[1])
    m = len(dr)
    la, lo, al = geo.displace(np.full(m, lat0), np.full(m, lon0), np.full(m, float(home[2])), dr)
    return geo.geodetic_to_ecef(la, lo, al).reshape(-1, 3)


def truth_sample(t_s: float, m: object) -> TruthSamples:
    """One epoch of truth from a SIM_STATE (position from its degE7 fields: its float ones are metres coarse)."""
    lat, lon = math.radians(m.lat_int * 1e-7), math.radians(m.lon_int * 1e-7)  # type: ignore[attr-defined]
    eul = np.array([[m.roll, m.pitch, m.yaw]], float)  # type: ignore[attr-defined]
    z3 = np.zeros((1, 3))
    vel = np.array([[m.vn, m.ve, m.vd]], float)  # type: ignore[attr-defined]
    return TruthSamples(np.array([t_s]), np.array([lat]), np.array([lon]), np.array([float(m.alt)]),  # type: ignore[attr-defined]
                        vel, eul, geo.euler_to_dcm(eul), z3, z3, z3)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.ardupilot_camera", description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, required=True, help="the SITL serial port (TCP on 127.0.0.1) to listen on")
    p.add_argument("--zenoh-connect", action="append", required=True, metavar="ENDPOINT")
    p.add_argument("--vehicle", default="uav1")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--home", default="-35.363261,149.165230,584", help="lat,lon,alt of the landmark field's centre")
    args = p.parse_args(argv)
    home = [float(x) for x in args.home.split(",")[:3]]

    from . import ardupilot_link as ardupilot

    model = make_scenario("paper").camera
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, 17]))
    cam = CameraSim(model, landmark_field(home, rng), np.random.default_rng(np.random.SeedSequence([args.seed, 18])))
    conn = ardupilot.connect(args.port, source_system=254)
    conn.wait_heartbeat(timeout=30)
    for msg_id in (ardupilot.ATTITUDE, ardupilot.SIM_STATE):
        conn.mav.command_long_send(1, 1, 511, 0, msg_id, PAIR_INTERVAL_US, 0, 0, 0, 0, 0)
    session = open_zenoh(args.zenoh_connect, [])
    pub = session.declare_publisher(tracks_key(args.vehicle))
    period_us = round(1e6 / args.rate)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    last_att_ms: int | None = None
    next_us, seq, published, last_request = None, 0, 0, time.monotonic()
    try:
        while not stop:
            m = conn.recv_match(blocking=True, timeout=0.5)
            if time.monotonic() - last_request > 5.0:  # re-ask: the autopilot forgets intervals when it reboots
                for msg_id in (ardupilot.ATTITUDE, ardupilot.SIM_STATE):
                    conn.mav.command_long_send(1, 1, 511, 0, msg_id, PAIR_INTERVAL_US, 0, 0, 0, 0, 0)
                last_request = time.monotonic()
            if m is None or m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                continue
            kind = m.get_type()
            if kind == "ATTITUDE":
                last_att_ms = m.time_boot_ms
            elif kind == "SIM_STATE" and last_att_ms is not None:
                t_us = last_att_ms * 1000
                if next_us is None or t_us + period_us < next_us:  # first frame, or the autopilot rebooted
                    next_us = t_us
                if t_us < next_us:
                    continue
                frame = cam.frame(truth_sample(t_us * 1e-6, m), seq)
                pub.put(tracks_codec.encode_tracks(
                    t_us, frame.ids, frame.uv, model.pixel_sigma, model.fx_px, model.fy_px, seq,
                    camera_id=frame.camera_id, source=SOURCE_IDEAL))  # fmt: skip
                seq, published = seq + 1, published + 1
                next_us = (t_us // period_us + 1) * period_us
    finally:
        pub.undeclare()
        session.close()
        conn.close()
        print(f"published {published} frames", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
