"""Analytic truth trajectories and the exact IMU signals they imply (strapdown physics in local-level NED).

A trajectory gives Euler angles and NED velocity as closed-form functions of time that accept complex
arguments, so every time derivative is taken by complex step (exact to round-off, no step-size trade-off).
Position is the integral of velocity over the WGS-84 ellipsoid, solved once to 1e-13 relative accuracy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp

from companion.nav import earth
from companion.nav.earth import G0_MPS2  # only the bank angle of a coordinated turn; the physics: normal gravity
from companion.nav.rotation import wrap_pi
from companion.nav.types import NavState

from . import geo

Arr = NDArray[np.float64]
GROUND_BELOW_START_M = 50.0  # fixed-wing: the ground (landmark bases, rendered ground) lies this far below the start
_H_CS = 1e-20  # complex step


def _window(t: NDArray, start: float, dur: float, blend: float) -> tuple[NDArray, NDArray]:
    """Smooth on/off window w(t) and its integral from 0.

    w = σ(k(t − c1)) − σ(k(t − c2)) with σ the logistic function (a tanh blend), ramping up over
    [start, start + blend] and down over [start + dur, start + dur + blend]; ∫w = dur exactly once it is over.
    Written with exp(−k(t − c)) only, which stays finite for t ≥ 0 (checked in Trajectory), and is analytic
    in t so complex-step differentiation applies.
    """
    k = 16.0 / blend  # σ(±8) = 3e-4 from the ends: the blend is done within its interval
    c1, c2 = start + 0.5 * blend, start + dur + 0.5 * blend
    e1, e2 = np.exp(-k * (t - c1)), np.exp(-k * (t - c2))
    w0 = (np.log1p(np.exp(k * c1)) - np.log1p(np.exp(k * c2))) / k
    return 1.0 / (1.0 + e1) - 1.0 / (1.0 + e2), (np.log1p(e1) - np.log1p(e2)) / k - w0


@dataclass(frozen=True)
class Trajectory:
    """Constant-speed flight with at most one smooth manoeuvre (turn and/or climb) and a constant crab angle.

    Course χ(t) = χ0 + ψ̇·∫w, flight-path angle γ(t) = γ·w(t), w the window of ``manoeuvre_s``
    (start, duration, blend) [s]. Velocity V[cos γ cos χ, cos γ sin χ, −sin γ]; Euler angles
    (roll = atan(V χ̇ / g0) for a coordinated turn, pitch = γ, yaw = χ − crab, yaw not wrapped).
    """

    name: str
    lat0_rad: float = float(np.deg2rad(30.0))
    lon0_rad: float = float(np.deg2rad(114.0))
    alt0_m: float = 50.0
    duration_s: float = 60.0
    speed_mps: float = 11.0
    course0_rad: float = float(np.deg2rad(30.0))
    crab_rad: float = 0.0
    turn_rate_rps: float = 0.0
    gamma_rad: float = 0.0
    manoeuvre_s: tuple[float, float, float] = (10.0, 30.0, 2.0)

    @property
    def ground_alt_m(self) -> float:
        """Height of the ground [m] (landmark bases, rendered ground)."""
        return self.alt0_m - GROUND_BELOW_START_M

    def __post_init__(self) -> None:
        start, dur, blend = self.manoeuvre_s
        if 16.0 / blend * (start + dur + blend) > 700.0:
            raise ValueError("manoeuvre too late or too sharp: exp() in the window would overflow")

    def _profile(self, t: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        w, iw = _window(np.asarray(t), *self.manoeuvre_s)
        return self.course0_rad + self.turn_rate_rps * iw, self.turn_rate_rps * w, self.gamma_rad * w

    def euler_rad(self, t: ArrayLike) -> NDArray:
        """(N, 3) roll, pitch, yaw [rad] (ZYX) at times t [s] (real or complex)."""
        chi, chi_dot, gamma = self._profile(t)
        roll = np.arctan(self.speed_mps * chi_dot / G0_MPS2)
        return np.stack([roll, gamma, chi - self.crab_rad], axis=-1)

    def vel_n_mps(self, t: ArrayLike) -> NDArray:
        """(N, 3) NED velocity [m/s] at times t [s] (real or complex)."""
        chi, _, gamma = self._profile(t)
        v, cg = self.speed_mps, np.cos(gamma)
        return np.stack([v * cg * np.cos(chi), v * cg * np.sin(chi), -v * np.sin(gamma)], axis=-1)


def make_trajectory(name: str, duration_s: float | None = None) -> Trajectory | MultirotorTrajectory:
    """The named reference trajectories: fixed-wing "paper", "turn", "climb", "crosswind" (default 60 s each) and
    the multirotor flights of :data:`MULTIROTOR` (their own default durations, see :func:`make_multirotor`)."""
    if name in MULTIROTOR:
        return make_multirotor(name, duration_s)
    d = 60.0 if duration_s is None else float(duration_s)
    kinds: dict[str, dict[str, object]] = {
        "paper": {},
        "turn": {"turn_rate_rps": float(np.deg2rad(6.0)), "manoeuvre_s": (10.0, 30.0, 2.0)},
        "climb": {"gamma_rad": float(np.deg2rad(8.0)), "manoeuvre_s": (10.0, 30.0, 3.0)},
        "crosswind": {"crab_rad": float(np.deg2rad(12.0))},
    }
    if name not in kinds:
        raise ValueError(f"unknown trajectory {name!r}; choose from {sorted(kinds) + sorted(MULTIROTOR)}")
    return Trajectory(name=name, duration_s=d, **kinds[name])  # type: ignore[arg-type]


def _smoothstep(t: NDArray, t0: ArrayLike, dur: ArrayLike) -> tuple[NDArray, NDArray]:
    """S((t − t0)/dur) and dS/dt for the nonic smoothstep S(s) = s⁵(126 − 420s + 540s² − 315s³ + 70s⁴).

    S rises from 0 to 1 over [t0, t0 + dur] with S' = 630 s⁴(1 − s)⁴, so its first four derivatives vanish at both
    ends: a velocity built from it leaves attitude C³ and body rates C². Exactly 0 or 1 outside (a hover is a
    hover); the pieces are chosen on the real part, so complex-step differentiation applies within each piece.
    """
    s = (t - t0) / dur
    inside = (s.real > 0.0) & (s.real < 1.0)
    si = np.where(inside, s, 0.0)
    poly = si**5 * (126.0 + si * (-420.0 + si * (540.0 + si * (-315.0 + 70.0 * si))))
    step = np.where(inside, poly, np.where(s.real >= 1.0, 1.0, 0.0))
    return step, np.where(inside, 630.0 * si**4 * (1.0 - si) ** 4 / dur, 0.0)


@dataclass(frozen=True)
class MultirotorTrajectory:
    """A multirotor: velocity and yaw as sums of smooth steps, roll and pitch from the thrust direction.

    ``vel_steps`` (start, duration [s], ΔvN, ΔvE, ΔvD [m/s]) add up to the NED velocity, ``yaw_steps`` (start,
    duration [s], Δyaw [rad]) to the yaw from ``yaw0_rad``; yaw is commanded independently of the course
    (sideways or backwards flight, spins in hover). The thrust is along body −z, so body z points along
    g·[0, 0, 1] − a (a the NED acceleration, g normal gravity at the start): roll = atan(a_y / √(a_x² + T²)),
    pitch = atan(−a_x / T) with T = g − a_D and a_x, a_y the acceleration forward and to the right of the heading.
    That ignores Coriolis, transport rate and the change of gravity with height (below 1e-3 m/s² here): the
    specific force is along −z to that level. The vehicle starts at rest on the ground at ``alt0_m``.
    """

    name: str
    duration_s: float
    vel_steps: tuple[tuple[float, float, float, float, float], ...] = ()
    yaw_steps: tuple[tuple[float, float, float], ...] = ()
    yaw0_rad: float = float(np.deg2rad(30.0))
    lat0_rad: float = float(np.deg2rad(30.0))
    lon0_rad: float = float(np.deg2rad(114.0))
    alt0_m: float = 50.0

    @property
    def ground_alt_m(self) -> float:
        """Height of the ground [m]: the take-off point."""
        return self.alt0_m

    def _vel_acc(self, t: NDArray) -> tuple[NDArray, NDArray]:
        steps = np.array(self.vel_steps, float).reshape(-1, 5)
        step, rate = _smoothstep(t[..., None], steps[:, 0], steps[:, 1])  # all steps at once: Truth calls this a lot
        return step @ steps[:, 2:], rate @ steps[:, 2:]

    def yaw_rad(self, t: ArrayLike) -> NDArray:
        """Yaw [rad] (not wrapped) at times t [s] (real or complex)."""
        steps = np.array(self.yaw_steps, float).reshape(-1, 3)
        return self.yaw0_rad + _smoothstep(np.asarray(t)[..., None], steps[:, 0], steps[:, 1])[0] @ steps[:, 2]

    def euler_rad(self, t: ArrayLike) -> NDArray:
        """(N, 3) roll, pitch, yaw [rad] (ZYX) at times t [s] (real or complex)."""
        t = np.asarray(t)
        _, a = self._vel_acc(t)
        yaw = self.yaw_rad(t)
        cy, sy = np.cos(yaw), np.sin(yaw)
        ax, ay = cy * a[..., 0] + sy * a[..., 1], -sy * a[..., 0] + cy * a[..., 1]
        thrust = float(geo.gravity(self.lat0_rad, self.alt0_m)) - a[..., 2]
        return np.stack([np.arctan(ay / np.sqrt(ax**2 + thrust**2)), np.arctan(-ax / thrust), yaw], axis=-1)

    def vel_n_mps(self, t: ArrayLike) -> NDArray:
        """(N, 3) NED velocity [m/s] at times t [s] (real or complex)."""
        return self._vel_acc(np.asarray(t))[0]


class _FlightPlan:
    """Builds a :class:`MultirotorTrajectory` leg by leg: each leg starts when the one before it has ended."""

    def __init__(self, yaw0_deg: float = 30.0) -> None:
        self.t, self.yaw = 0.0, math.radians(yaw0_deg)
        self.yaw0 = self.yaw
        self.vel: list[tuple[float, float, float, float, float]] = []
        self.yaws: list[tuple[float, float, float]] = []

    def wait(self, dur_s: float) -> _FlightPlan:
        self.t += dur_s
        return self

    def until(self, t_s: float) -> _FlightPlan:
        if t_s < self.t:
            raise ValueError(f"flight plan already at {self.t:.1f} s, later than {t_s:.1f} s")
        self.t = t_s
        return self

    def move(self, rel_deg: float, dist_m: float, speed_mps: float, accel_s: float, up_m: float = 0.0) -> _FlightPlan:
        """Fly ``dist_m`` horizontally towards heading + ``rel_deg`` (90: sideways right, 180: backwards) and
        ``up_m`` up, at ``speed_mps`` along the path, from rest to rest: accelerate over ``accel_s``, cruise,
        stop over ``accel_s`` (the same ramp twice, so the displacement is exact)."""
        course = self.yaw + math.radians(rel_deg)
        d = np.array([dist_m * math.cos(course), dist_m * math.sin(course), -up_m])
        cruise = float(np.linalg.norm(d)) / speed_mps
        v = d / cruise
        self.vel += [(self.t, accel_s, *v.tolist()), (self.t + cruise, accel_s, *(-v).tolist())]  # type: ignore[list-item]
        self.t += cruise + accel_s
        return self

    def climb(self, up_m: float, speed_mps: float = 2.5, accel_s: float = 3.0) -> _FlightPlan:
        return self.move(0.0, 0.0, speed_mps, accel_s, up_m)

    def turn(self, dyaw_deg: float, dur_s: float) -> _FlightPlan:
        """Yaw by ``dyaw_deg`` in place (or while moving) over ``dur_s``; peak rate 2.46 × the mean."""
        self.yaws.append((self.t, dur_s, math.radians(dyaw_deg)))
        self.yaw += math.radians(dyaw_deg)
        self.t += dur_s
        return self

    def build(self, name: str, duration_s: float) -> MultirotorTrajectory:
        return MultirotorTrajectory(name, duration_s, tuple(self.vel), tuple(self.yaws), self.yaw0)


def _take_off() -> _FlightPlan:
    """On the ground 5 s, climb 25 m at 2.5 m/s (13 s), hover 2 s: airborne and still from t = 20 s."""
    return _FlightPlan().wait(5.0).climb(25.0).wait(2.0)


def _survey() -> _FlightPlan:
    p = _take_off()
    for k in range(4):  # 80 m legs at 6 m/s, 20 m steps across at 4 m/s; stop, then face the next leg
        p.move(0.0, 80.0, 6.0, 4.0).wait(3.0)
        if k < 3:
            side = 90.0 if k % 2 == 0 else -90.0
            p.turn(side, 4.0).move(0.0, 20.0, 4.0, 3.0).wait(2.0).turn(side, 4.0)
    return p


# name → (flight plan, default duration [s]); docs/multirotor.md describes each one
MULTIROTOR: dict[str, tuple[Callable[[], _FlightPlan], float]] = {
    "hover": (lambda: _take_off(), 60.0),
    "sideways": (
        lambda: _take_off()
        .move(90.0, 60.0, 5.0, 4.0).wait(3.0).move(180.0, 60.0, 5.0, 4.0).wait(3.0)
        .move(-90.0, 60.0, 5.0, 4.0).wait(3.0).move(0.0, 60.0, 5.0, 4.0),
        110.0,
    ),
    "yaw_spin": (
        lambda: _take_off().turn(360.0, 10.0).wait(5.0).turn(-360.0, 10.0).wait(5.0).turn(360.0, 8.0).wait(2.0)
        .move(0.0, 60.0, 5.0, 4.0),
        85.0,
    ),
    "survey": (_survey, 170.0),
    # Land, sit on the ground through the swap (the autopilot's reboot fault, see sitl/scenarios.py), fly again.
    "battery_swap": (
        lambda: _take_off().move(0.0, 60.0, 5.0, 4.0).wait(2.0).climb(-25.0, 2.0, 3.0).until(95.0).climb(25.0)
        .wait(2.0).move(90.0, 60.0, 5.0, 4.0),
        135.0,
    ),
}  # fmt: skip


def make_multirotor(name: str, duration_s: float | None = None) -> MultirotorTrajectory:
    """A multirotor flight of :data:`MULTIROTOR`; ``duration_s`` cuts it short or hovers on (default its own)."""
    plan, default_s = MULTIROTOR[name]
    return plan().build(name, default_s if duration_s is None else float(duration_s))


AnyTrajectory = Trajectory | MultirotorTrajectory


@dataclass(frozen=True)
class TruthSamples:
    """Truth at N epochs. Yaw in ``euler_rad`` is wrapped to [−π, π)."""

    t: Arr
    lat_rad: Arr
    lon_rad: Arr
    alt_m: Arr
    vel_n_mps: Arr
    euler_rad: Arr
    C_b_n: Arr
    omega_ib_b_rps: Arr
    f_b_mps2: Arr
    omega_nb_b_rps: Arr

    def at(self, i: int) -> TruthSamples:
        """The single epoch i, as length-1 arrays."""
        return TruthSamples(*(getattr(self, f)[i : i + 1] for f in self.__dataclass_fields__))


class Truth:
    """Position by integration of the trajectory's velocity; attitude, rates and specific force in closed form."""

    def __init__(self, traj: AnyTrajectory) -> None:
        self.traj = traj

        def rhs(_t: float, y: Arr) -> list[float]:
            v = traj.vel_n_mps(np.array([_t]))[0]
            R_M, R_N = earth.radii(float(y[0]))
            return [v[0] / (R_M + y[2]), v[1] / ((R_N + y[2]) * np.cos(y[0])), -v[2]]

        y0 = [traj.lat0_rad, traj.lon0_rad, traj.alt0_m]
        sol = solve_ivp(rhs, (0.0, traj.duration_s), y0, method="DOP853", rtol=1e-13, atol=1e-15, dense_output=True)
        if not sol.success:
            raise RuntimeError(f"truth integration failed: {sol.message}")
        self._pos = sol.sol

    def state(self, t: ArrayLike) -> TruthSamples:
        """Truth at times t [s] within [0, duration]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if t.size and (t.min() < -1e-9 or t.max() > self.traj.duration_s + 1e-9):
            raise ValueError(f"time outside the trajectory [0, {self.traj.duration_s}] s")
        lat, lon, alt = self._pos(t)
        tc = t + 1j * _H_CS
        ec, vc = self.traj.euler_rad(tc), self.traj.vel_n_mps(tc)
        eul, deul, v, vdot = ec.real, ec.imag / _H_CS, vc.real, vc.imag / _H_CS
        C = geo.euler_to_dcm(eul)
        r, p = eul[:, 0], eul[:, 1]
        rd, pd, yd = deul.T
        sr, cr, sp, cp = np.sin(r), np.cos(r), np.sin(p), np.cos(p)
        w_nb = np.stack([rd - yd * sp, pd * cr + yd * sr * cp, -pd * sr + yd * cr * cp], axis=-1)
        w_ie, w_en = geo.earth_rate_n(lat), geo.transport_rate_n(lat, alt, v)
        w_ib = w_nb + np.einsum("nji,nj->ni", C, w_ie + w_en)
        f_n = vdot + np.cross(2.0 * w_ie + w_en, v)
        f_n[:, 2] -= geo.gravity(lat, alt)
        f_b = np.einsum("nji,nj->ni", C, f_n)
        eul = eul.copy()
        eul[:, 2] = wrap_pi(eul[:, 2])
        return TruthSamples(t, lat, lon, alt, v, eul, C, w_ib, f_b, w_nb)

    def imu_increments(self, t0: ArrayLike, t1: ArrayLike, n_nodes: int = 6) -> tuple[Arr, Arr]:
        """(Δθ, Δv), each (N, 3): ∫ω_ib^b dt and ∫f^b dt over [t0_i, t1_i] by Gauss–Legendre quadrature."""
        t0, t1 = np.atleast_1d(np.asarray(t0, float)), np.atleast_1d(np.asarray(t1, float))
        x, w = np.polynomial.legendre.leggauss(n_nodes)
        half, mid = 0.5 * (t1 - t0), 0.5 * (t1 + t0)
        s = self.state((mid[:, None] + half[:, None] * x).ravel())
        wt = half[:, None] * w
        shape = (len(t0), n_nodes, 3)
        dtheta = np.einsum("nk,nkj->nj", wt, s.omega_ib_b_rps.reshape(shape))
        return dtheta, np.einsum("nk,nkj->nj", wt, s.f_b_mps2.reshape(shape))

    def nav_state(self, t: float) -> NavState:
        """The truth as a nav-core state (zero biases)."""
        s = self.state([t])
        lat, lon, alt = float(s.lat_rad[0]), float(s.lon_rad[0]), float(s.alt_m[0])
        return NavState(float(t), lat, lon, alt, s.vel_n_mps[0], s.C_b_n[0])
