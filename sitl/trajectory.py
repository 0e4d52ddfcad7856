"""Analytic truth trajectories and the exact IMU signals they imply (strapdown physics in local-level NED).

A trajectory gives Euler angles and NED velocity as closed-form functions of time that accept complex
arguments, so every time derivative is taken by complex step (exact to round-off, no step-size trade-off).
Position is the integral of velocity over the WGS-84 ellipsoid, solved once to 1e-13 relative accuracy.
"""

from __future__ import annotations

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


def make_trajectory(name: str, duration_s: float | None = None) -> Trajectory:
    """The named reference trajectories: "paper", "turn", "climb", "crosswind" (default 60 s each)."""
    d = 60.0 if duration_s is None else float(duration_s)
    kinds: dict[str, dict[str, object]] = {
        "paper": {},
        "turn": {"turn_rate_rps": float(np.deg2rad(6.0)), "manoeuvre_s": (10.0, 30.0, 2.0)},
        "climb": {"gamma_rad": float(np.deg2rad(8.0)), "manoeuvre_s": (10.0, 30.0, 3.0)},
        "crosswind": {"crab_rad": float(np.deg2rad(12.0))},
    }
    if name not in kinds:
        raise ValueError(f"unknown trajectory {name!r}; choose from {sorted(kinds)}")
    return Trajectory(name=name, duration_s=d, **kinds[name])  # type: ignore[arg-type]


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

    def __init__(self, traj: Trajectory) -> None:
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
