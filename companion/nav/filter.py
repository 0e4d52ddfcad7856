"""Error-state Kalman filter over the strapdown INS; its covariance is owned by :class:`.covariance.Covariance`.

The nominal state is integrated by :class:`companion.nav.strapdown.Strapdown` at the IMU rate. The error
covariance is propagated in steps of at most ``cov_interval_s`` with Φ = I + FΔt + ½(FΔt)² and the
discrete process noise Q_d = ½(Φ G Q_c Gᵀ Φᵀ + G Q_c Gᵀ)Δt (trapezoidal), where Q_c holds the IMU noise
densities and bias random walks. After every fused measurement the estimated error is removed from the
nominal state (closed loop) and the error state is reset to zero with the attitude reset Jacobian.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from . import earth
from . import state as st
from .chi2 import chi2_ppf
from .config import FilterConfig
from .covariance import Covariance
from .gps import Measurement
from .rotation import rotvec_to_dcm
from .strapdown import Strapdown
from .types import AidStatus, ImuSample, NavState

Array = NDArray[np.float64]


@lru_cache(maxsize=64)
def chi2_gate(prob: float, dof: int) -> float:
    return chi2_ppf(prob, dof)


def process_noise(imu) -> Array:
    """Q_c: the continuous process noise of the 12 noise inputs (gyro and accelerometer white noise, their bias
    random walks; see :func:`companion.nav.state.noise_input` for G), from the IMU settings (``FilterConfig.imu``)."""
    return np.diag(
        [imu.gyro_noise_rps_per_sqrt_hz**2] * 3
        + [imu.accel_noise_mps2_per_sqrt_hz**2] * 3
        + [imu.gyro_bias_rw_rps_per_sqrt_s**2] * 3
        + [imu.accel_bias_rw_mps2_per_sqrt_s**2] * 3
    )


def initial_covariance(cfg: FilterConfig) -> Array:
    s = cfg.init
    sig = np.array(
        [s.pos_ne_m, s.pos_ne_m, s.pos_d_m]
        + [s.vel_mps] * 3
        + [s.roll_pitch_rad, s.roll_pitch_rad, s.yaw_rad]
        + [s.gyro_bias_rps] * 3
        + [s.accel_bias_mps2] * 3
    )
    return np.diag(sig**2)


def clone_slots(cfg: FilterConfig) -> int:
    """How many 6-state clones the error state holds: the sliding window's length, or the single-pair keyframe."""
    v = cfg.vision
    return max(1, v.window_length) if v.enabled and v.mode == "window" else 1


class ErrorStateFilter:
    """15-state ESKF plus 6-state clones (position and attitude at past camera frames: the single-pair mode's
    keyframe in slot 0, or the sliding window's clones, :func:`clone_slots`).

    The nominal state is the strapdown's; the covariance is :class:`Covariance`'s, changed only through the
    operations here (propagate/flush, fuse, clone, drop_clone, forget, inflate, reset_heading, set_process_noise)
    and read as ``P``."""

    def __init__(self, cfg: FilterConfig, nav: NavState, P0: Array | None = None) -> None:
        self.cfg = cfg
        self.ins = Strapdown(nav)
        self._cov = Covariance(initial_covariance(cfg) if P0 is None else P0, clone_slots(cfg))
        self.set_process_noise(cfg.imu)
        self._acc = (0.0,) * 7  # Σ bias-corrected Δθ (3), Δv (3) and dt since the last covariance step
        self.clones: list[NavState | None] = [None] * clone_slots(cfg)  # each slot's nominal state at its frame
        # A heading at its placeholder σ is unknown (tilt only: the navigator keeps it uncorrelated) until a heading
        # source sets it (reset_heading).
        self.heading_known = bool(self._cov.P[st.HEADING, st.HEADING] < cfg.heading.unknown_sd_rad**2)
        self._gap: tuple[float, float] | None = None  # an IMU gap the next covariance step bridges (s, sample dt)

    def set_process_noise(self, imu) -> None:
        """Q_c from the IMU settings (:func:`process_noise`), used from the next covariance step on (a live
        parameter change of the noise densities comes through here)."""
        self._cov.set_process_noise(process_noise(imu), st.noise_input(self.nav))

    # -- state access ----------------------------------------------------------------------------------
    @property
    def nav(self) -> NavState:
        return self.ins.state

    @property
    def time_s(self) -> float:
        return self.ins.state.time_s

    @property
    def P(self) -> Array:
        """The error covariance (n × n, :attr:`n_state`), read-only: it changes only through the named operations."""
        return self._cov.P

    @property
    def n_state(self) -> int:
        return self._cov.n

    @property
    def clone_nav(self) -> NavState | None:
        """The nominal state of clone slot 0 (the single-pair mode's keyframe)."""
        return self.clones[0]

    def _present(self) -> list[int]:
        return [k for k, c in enumerate(self.clones) if c is not None]

    def accel_n_mps2(self) -> Array:
        """Kinematic acceleration in n (specific force plus gravity), for extrapolating back in time."""
        g = np.array([0.0, 0.0, earth.gravity(self.nav.lat_rad, self.nav.alt_m)])
        return self.nav.C_b_n @ self.last_f_b_mps2 + g

    def state_at(self, dt_back: float, nav: NavState | None = None) -> NavState:
        """Nominal state ``dt_back`` seconds ago by first-order back-extrapolation (for late measurements).

        ``nav`` replaces the current nominal state (an iterate of the iterated update)."""
        s = self.nav if nav is None else nav
        if dt_back == 0.0:
            return s.copy()
        lat, lon, alt = earth.displace(s.lat_rad, s.lon_rad, s.alt_m, -s.vel_n_mps * dt_back)
        out = s.copy()
        out.time_s = s.time_s - dt_back
        out.lat_rad, out.lon_rad, out.alt_m = lat, lon, alt
        out.vel_n_mps = s.vel_n_mps - self.accel_n_mps2() * dt_back
        out.C_b_n = s.C_b_n @ rotvec_to_dcm(-self.last_omega_ib_b_rps * dt_back)
        return out

    # -- propagation -------------------------------------------------------------------------------------
    @property
    def last_f_b_mps2(self) -> Array:
        """Bias-corrected specific force of the last IMU interval."""
        return self.ins.f_b_mps2

    @property
    def last_omega_ib_b_rps(self) -> Array:
        """Bias-corrected angular rate of the last IMU interval."""
        return self.ins.omega_ib_b_rps

    def propagate(self, imu: ImuSample) -> None:
        # The strapdown step also sums the bias-corrected increments for the covariance step (one kernel call).
        self._acc = self.ins.step_accumulate(imu, self._acc)
        if self._acc[6] >= self.cfg.cov_interval_s - 1e-9:
            self.flush()

    def flush(self) -> None:
        """Propagate the covariance over the IMU intervals integrated since the last call."""
        dt = self._acc[6]
        if dt <= 0.0:
            return
        a = self._acc
        F = st.error_dynamics(self.nav, (a[3] / dt, a[4] / dt, a[5] / dt))  # F holds no body rate: a[0:3] unused
        F *= dt
        extra = None
        if self._gap is not None:  # this step bridged an IMU gap with one held sample (bridge_gap)
            extra = self._gap_noise(F * (1.0 / dt), *self._gap)
            self._gap = None
        if self.cfg.tilt_heading_noise and self.heading_known:
            extra = self._tilt_heading_noise(dt, extra)
        self._cov.propagate(F, dt, any(c is not None for c in self.clones), extra)
        self._acc = (0.0,) * 7

    def _tilt_heading_noise(self, dt: float, extra: Array | None) -> Array | None:
        """The first-order model's blind spot as horizontal velocity noise over ``dt``: F_vφ = [f̂×] with
        f̂ = f + δf, δf ≈ g × (the tilt error), so the true δv̇ differs from the model's by [δf×]φ, whose
        horizontal part is about g σ_tilt σ_heading. Taken as white (its variance rate that squared, per second):
        large while the tilt is still degrees off and the heading uncertain (it keeps the spurious specific force
        from making the heading look observable), negligible once either is small. Not while the heading is
        unknown: the navigator then keeps it uncorrelated and holds the velocity error of an unknown heading."""
        d = self._cov.P.diagonal()
        a = st.ATT.start
        var = earth.G0_MPS2**2 * (d[a] + d[a + 1]) * d[a + 2] * dt
        if var <= 0.0:
            return extra
        out = np.zeros((9, 9)) if extra is None else extra
        out[3, 3] += var
        out[4, 4] += var
        return out

    def bridge_gap(self, gap_s: float, sample_dt_s: float) -> None:
        """Call before an IMU gap of ``gap_s`` is bridged by holding one sample of ``sample_dt_s`` (its rates
        integrated over the whole gap). That sample's white noise, σ = density/√dt, then acts as a constant error
        for the whole gap instead of averaging out; the covariance step that covers the gap adds it (see
        :meth:`_gap_noise`)."""
        self.flush()
        self._gap = (gap_s, sample_dt_s)

    def _gap_noise(self, F: Array, gap_s: float, sample_dt_s: float) -> Array:
        """Covariance [pos, vel, att] of a constant rate error w and specific-force error a held for T = gap:
        φ = −wT, δv = F_vφ·(−w)T²/2 + aT, δr = F_rv F_vφ·(−w)T³/6 + aT²/2 (w, a isotropic, σ² = density²/dt)."""
        n, T = self.cfg.imu, gap_s
        F_rv, F_vphi, eye = F[st.POS, st.VEL], F[st.VEL, st.ATT], np.eye(3)
        J_w = np.vstack([F_rv @ F_vphi * (T**3 / 6.0), F_vphi * (T**2 / 2.0), eye * T])
        J_a = np.vstack([F_rv * (T**2 / 2.0), eye * T, np.zeros((3, 3))])
        var_w = n.gyro_noise_rps_per_sqrt_hz**2 / sample_dt_s
        var_a = n.accel_noise_mps2_per_sqrt_hz**2 / sample_dt_s
        return var_w * (J_w @ J_w.T) + var_a * (J_a @ J_a.T)

    def forget(self, states: slice | list[int], sd: float | list[float]) -> None:
        """Forget what the filter knows about ``states`` (a slice of :mod:`.state` or indices): uncorrelated with
        every other state, with 1σ ``sd`` (one per state, or one for all). Used at gate timeouts: position or
        velocity before the fix is fused again (the fix then sets them), the heading error φ_D for vision."""
        idx = list(range(self.n_state)[states]) if isinstance(states, slice) else list(states)
        sds = [float(sd)] * len(idx) if isinstance(sd, int | float) else list(sd)
        if len(sds) != len(idx):
            raise ValueError(f"{len(idx)} states but {len(sds)} standard deviations")
        self.flush()
        self._cov.forget(idx, sds)

    def inflate(self, states: list[int], var: list[float]) -> None:
        """Add variance ``var`` to ``states`` (indices of :mod:`.state`): a model error the IMU noise does not hold,
        e.g. the velocity error of integrating the acceleration along an unknown heading."""
        self.flush()
        self._cov.inflate(list(states), list(var))

    def reset_heading(self, dpsi: float, sd: float) -> None:
        """Turn the solution by ``dpsi`` about down (a heading from another source: vision, the yaw estimator, a
        prior): the nominal attitude and the clones', C⁺ = Rz(dpsi) C, then the heading's 1σ set to ``sd``
        (:meth:`Covariance.reset_heading`). Position and velocity stay: they never depended on it."""
        self.flush()
        self.heading_known = True
        Rz = rotvec_to_dcm(np.array([0.0, 0.0, dpsi]))
        self.nav.C_b_n = Rz @ self.nav.C_b_n
        for c in self.clones:
            if c is not None:
                c.C_b_n = Rz @ c.C_b_n
        self._cov.reset_heading(dpsi, sd, self._present())

    # -- cloning -----------------------------------------------------------------------------------------
    def clone(self, dt_back: float = 0.0, slot: int = 0) -> NavState:
        """Clone position and attitude errors at ``dt_back`` before now into ``slot`` (a camera frame)."""
        self.flush()
        self._cov.clone(dt_back, slot)
        nav = self.clones[slot] = self.state_at(dt_back)
        return nav

    def drop_clone(self, slot: int | None = None) -> None:
        """Marginalize clone ``slot`` (None: every clone)."""
        for k in range(len(self.clones)) if slot is None else [slot]:
            self.clones[k] = None
        self._cov.drop_clone(slot)

    # -- measurement update ---------------------------------------------------------------------------
    def fuse(
        self,
        meas: Measurement,
        gate_prob: float,
        relinearize: Callable[[NavState, NavState | None], Measurement | None] | None = None,
        iterations: int = 1,
        slot: int = 0,
    ) -> AidStatus:
        """χ²-gated Kalman update, closed-loop correction and reset. Returns the aid-source status record.

        With ``relinearize`` (the measurement function of the current and clone nominal states) the update is
        iterated (IEKF in error-state form): at iterate e_i the model is re-linearized about x̂ ⊖ e_i and
        e_{i+1} = K_i (y_i + H_i e_i). This matters for vision while the heading error is still tens of degrees.
        ``slot``: the clone whose iterate ``relinearize`` is given. A measurement narrower than the state (GPS: the
        21-state layout) has zero columns for the further clones.
        """
        self.flush()
        H, R, y = meas.H, meas.R, meas.y
        if H.shape[1] < self.n_state:
            H = np.pad(H, ((0, 0), (0, self.n_state - H.shape[1])))
        S, nis = self._cov.innovation(y, H, R)
        dof = len(y)
        ratio = nis / chi2_gate(gate_prob, dof)
        status = dict(innovation=y.copy(), innovation_var=S.diagonal().copy(), nis=nis, test_ratio=ratio)
        if not math.isfinite(nis) or not np.isfinite(H).all():
            return AidStatus(meas.source, meas.time_s, False, "invalid", **status)
        if ratio > 1.0:
            return AidStatus(meas.source, meas.time_s, False, "gated", **status)
        y_lin = y
        if relinearize is not None and iterations > 1:
            e = np.zeros(self.n_state)
            for _ in range(iterations - 1):
                e_new = self._cov.gain_times(y_lin, H, R)
                # Re-linearize only while the step is large enough to change the model (≈ 0.3° of attitude).
                if np.max(np.abs(e_new[st.ATT] - e[st.ATT])) < 5e-3:
                    break
                e = e_new
                cur, key = self._iterate_states(e, slot)
                m_i = relinearize(cur, key)
                if m_i is None:
                    break
                H, R = m_i.H, m_i.R
                y_lin = m_i.y + H @ e
        self._inject(self._cov.update(y_lin, H, R))
        return AidStatus(meas.source, meas.time_s, True, "fused", **status)

    def _iterate_states(self, e: Array, slot: int = 0) -> tuple[NavState, NavState | None]:
        cur = self.nav.copy()
        st.correct(cur, e[: st.N_CORE])
        key = self.clones[slot]
        if key is not None:
            key = key.copy()
            _correct_clone(key, e, slot)
        return cur, key

    def _inject(self, dx: Array) -> None:
        """Closed-loop correction: the estimated error ``dx`` removed from the nominal state (and the clones'),
        then the ESKF reset of the covariance (:meth:`Covariance.reset`)."""
        st.correct(self.nav, dx[: st.N_CORE])
        present = self._present()
        for k in present:
            _correct_clone(self.clones[k], dx, k)  # type: ignore[arg-type]
        self._cov.reset(dx, present)

    def healthy(self) -> bool:
        """Finite nominal state and a finite covariance with a non-negative diagonal (cheap: the IMU path)."""
        s = self.nav
        if not (math.isfinite(s.lat_rad) and math.isfinite(s.alt_m) and math.isfinite(sum(s.vel_n_mps.tolist()))):
            return False
        return self._cov.healthy()


def _correct_clone(nav: NavState, dx: Array, slot: int) -> None:
    """Remove clone ``slot``'s estimated position and attitude errors from its nominal state."""
    cpos, catt = st.clone_slices(slot)
    cdx = np.zeros(st.N_CORE)
    cdx[st.POS] = dx[cpos]
    cdx[st.ATT] = dx[catt]
    st.correct(nav, cdx)
