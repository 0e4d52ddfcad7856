"""The error covariance P and the only operations that write it (the idea of OpenVINS' ``StateHelper``).

:class:`Covariance` is the one owner of P: every change goes through a named operation here (``propagate``,
``update``, ``clone``, ``drop_clone``, ``forget``, ``inflate``, ``reset``, ``reset_heading``,
``set_process_noise``); ``P`` reads as a read-only view, so no other module or test can write it. filterpy's
``KalmanFilter`` stays the engine of the update, imported at the first update: ``import filterpy`` loads every
filterpy subpackage and, through ``filterpy.stats``, all of ``scipy.stats``, which nothing before the first
measurement needs. The caller (:class:`companion.nav.filter.ErrorStateFilter`) owns the nominal state and decides
when to call which operation; the index layout is :mod:`companion.nav.state`'s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from . import state as st

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter

Array = NDArray[np.float64]


class Covariance:
    """P (the 15 core error states and ``n_clones`` 6-state clones; 21×21 with the one clone of the single-pair
    mode) and the operations that change it."""

    def __init__(self, P0: Array, n_clones: int = 1) -> None:
        """``P0``: the core block (15×15; the clones start absent, their rows and columns zero) or the whole P."""
        P0 = np.asarray(P0, float)
        n = st.n_state(n_clones)
        if P0.shape not in ((st.N_CORE, st.N_CORE), (n, n)):
            raise ValueError(f"P0 must be {st.N_CORE}×{st.N_CORE} or {n}×{n}, not {P0.shape}")
        P = np.zeros((n, n))
        P[: P0.shape[0], : P0.shape[1]] = P0
        self._P = P
        self._kf: KalmanFilter | None = None  # made at the first update
        self.n = n
        self._gqg_diag = np.zeros(st.N_CORE)
        self._ok = True
        self._checked: Array | None = None  # the P array _ok was computed for

    @property
    def P(self) -> Array:
        """A read-only view: P changes only through this class's operations."""
        v = self._P.view()
        v.flags.writeable = False
        return v

    def set_process_noise(self, Qc: Array, G: Array) -> None:
        """Q_c (12×12, :func:`companion.nav.filter.process_noise`) through G (15×12, :func:`state.noise_input`),
        used from the next :meth:`propagate` on. Only diag(G Q_c Gᵀ) is kept: it is diagonal and the same at
        every attitude, as each sensor's noise is isotropic (C Q Cᵀ = Q; a test checks)."""
        self._gqg_diag = np.diag(G @ Qc @ G.T).copy()

    def propagate(self, F_dt: Array, dt: float, has_clone: bool, extra_pva: Array | None = None) -> None:
        """One covariance step over ``dt`` with the error dynamics ``F_dt`` = FΔt (15×15, :func:`state.
        error_dynamics` times Δt): Φ = I + FΔt + ½(FΔt)² and Qd = ½(Φ Q Φᵀ + Q)Δt (trapezoidal), i.e.
        P⁺ = Φ (P + ½QΔt) Φᵀ + ½QΔt on the core block and Φ P on the clones' columns. ``extra_pva`` (9×9) is
        added to the position, velocity and attitude block afterwards (the noise of a bridged IMU gap)."""
        Phi = F_dt @ F_dt
        Phi *= 0.5
        Phi += F_dt
        Phi.reshape(-1)[:: st.N_CORE + 1] += 1.0  # Φ = I + FΔt + ½(FΔt)²
        half_q = (0.5 * dt) * self._gqg_diag
        P = self._P
        if not P.flags.c_contiguous:  # the diagonal view below needs it (every P made here is)
            P = self._P = np.ascontiguousarray(P)
        n = st.N_CORE
        diag = P.reshape(-1)[: n * (self.n + 1) : self.n + 1]  # a view: P is C-contiguous
        diag += half_q
        if not has_clone:  # the clones' rows and columns are zero (drop_clone): the core block alone
            P[:n, :n] = Phi @ P[:n, :n] @ Phi.T
        else:
            T = Phi @ P[:n]
            P[:n, :n] = T[:, :n] @ Phi.T
            P[:n, n:] = T[:, n:]
            P[n:, :n] = T[:, n:].T
        diag += half_q
        if extra_pva is not None:
            P[:9, :9] += extra_pva
        self._ok = self._check()
        self._checked = P

    def innovation(self, y: Array, H: Array, R: Array) -> tuple[Array, float]:
        """S = H P Hᵀ + R and the normalized innovation squared yᵀ S⁻¹ y (inf when S is singular)."""
        S = H @ self._P @ H.T + R
        try:
            nis = float(y @ np.linalg.solve(S, y))
        except np.linalg.LinAlgError:
            nis = float("inf")
        return S, nis

    def gain_times(self, y: Array, H: Array, R: Array) -> Array:
        """K y = P Hᵀ (H P Hᵀ + R)⁻¹ y without changing P (an iterate of the iterated update)."""
        P = self._P
        return P @ H.T @ np.linalg.solve(H @ P @ H.T + R, y)

    def update(self, y: Array, H: Array, R: Array) -> Array:
        """Kalman update with the innovation ``y``; returns the estimated error δx̂ (21). The caller removes it
        from the nominal state and then calls :meth:`reset`."""
        kf = self._kf
        if kf is None:
            from filterpy.kalman import KalmanFilter

            kf = self._kf = KalmanFilter(dim_x=self.n, dim_z=2)
        kf.x = np.zeros((self.n, 1))
        kf.P = self._P
        kf.update(y.reshape(-1, 1), R=R, H=H)
        self._P = kf.P
        return kf.x.ravel()

    def reset(self, dx: Array, clones: Sequence[int]) -> None:
        """ESKF reset after the closed-loop correction by ``dx``: P⁺ = G P Gᵀ with G the identity except its
        attitude blocks (:func:`state.reset_jacobian`; the core's and those of the present ``clones``; no heading
        term in the tilt rows while the heading is a placeholder, variance ≥ ``state.PLACEHOLDER_HEADING_VAR``),
        applied to those rows and columns only."""
        P = self._P.copy()
        atts = [st.ATT] + [st.clone_slices(k)[1] for k in clones]
        blocks = [(b, st.reset_jacobian(dx[b], P[b.stop - 1, b.stop - 1] >= st.PLACEHOLDER_HEADING_VAR)) for b in atts]
        for b, Gb in blocks:  # the blocks are disjoint: G P Gᵀ one block at a time
            P[b, :] = Gb @ P[b, :]
            P[:, b] = P[:, b] @ Gb.T
        self._P = 0.5 * (P + P.T)

    def clone(self, dt_back: float, slot: int = 0) -> None:
        """Stochastic clone of the position and attitude errors ``dt_back`` before now into ``slot``: P⁺ = J P Jᵀ
        with the slot's rows of J picking δr − δv·dt_back and φ (replacing what the slot held; with one slot,
        any earlier clone is dropped)."""
        c = slice(st.clone_slices(slot)[0].start, st.n_state(slot + 1))
        P = self._P.copy()
        rows = np.vstack([P[st.POS] - dt_back * P[st.VEL], P[st.ATT]])  # the slot's rows of J P (6 × n)
        P[c, :] = rows
        P[:, c] = rows.T
        P[c, c] = np.hstack([rows[:, st.POS] - dt_back * rows[:, st.VEL], rows[:, st.ATT]])  # J P Jᵀ's block
        self._P = P

    def drop_clone(self, slot: int | None = None) -> None:
        """Marginalize clone ``slot`` (None: every clone): its rows and columns zero."""
        b = slice(st.N_CORE, self.n) if slot is None else slice(st.clone_slices(slot)[0].start, st.n_state(slot + 1))
        P = self._P
        P[b, :] = 0.0
        P[:, b] = 0.0

    def forget(self, idx: list[int], sd: list[float]) -> None:
        """States ``idx`` uncorrelated with every other, with 1σ ``sd``: their rows and columns cleared."""
        P = self._P.copy()
        P[idx, :] = 0.0
        P[:, idx] = 0.0
        P[idx, idx] = np.square(sd)
        self._P = P

    def inflate(self, idx: list[int], var: list[float]) -> None:
        """Variance ``var`` added to states ``idx`` (a model error the process noise does not hold)."""
        P = self._P.copy()
        P[idx, idx] += np.asarray(var, float)
        self._P = P

    def reset_heading(self, dpsi: float, sd: float, clones: Sequence[int]) -> None:
        """After the nominal attitude (and the present ``clones``') was rotated by ``dpsi`` about down,
        C⁺ = Rz(dpsi) C: the attitude errors rotate with it, φ⁺ = Rz φ, and the heading error φ_D is then set to
        1σ ``sd``, uncorrelated with every other state (what the filter knew of it is replaced)."""
        c, s_ = math.cos(dpsi), math.sin(dpsi)
        Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        P = self._P.copy()
        for b in [st.ATT] + [st.clone_slices(k)[1] for k in clones]:
            P[b, :] = Rz @ P[b, :]
            P[:, b] = P[:, b] @ Rz.T
        self._P = 0.5 * (P + P.T)
        self.forget([st.HEADING], [sd])

    def healthy(self) -> bool:
        """A finite P with a non-negative diagonal (checked once per change of P: this runs per IMU sample)."""
        if self._checked is not self._P:  # P is replaced, not mutated in place, except by propagate()
            self._ok = self._check()
            self._checked = self._P
        return self._ok

    def _check(self) -> bool:
        P = self._P
        # The ufuncs' reduce directly: P.sum() and .min() go through numpy's Python wrappers (per covariance step).
        return bool(math.isfinite(float(np.add.reduce(P, None))) and float(np.minimum.reduce(P.diagonal())) >= 0.0)
