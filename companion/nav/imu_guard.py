"""IMU input conditioning on sensor time: an isolated sample that the following ones contradict is the outlier.

One corrupt sample must not outweigh the stream: a timestamp off the stream (ahead, or far back) would make the
navigator bridge a gap with it and then drop the real samples behind it as out of order, or reset; an in-range
value spike (just under the "absurd" limits) would be integrated into an attitude error the aiding never recovers.

A sample that continues the released stream is released at once, so the common path adds no latency. It continues
the stream when its step from the last released sample is in (0, STEP_FACTOR typical intervals] and its rates
differ from that sample's by no more than the vehicle can change them in that step (:meth:`ImuGuard.plausible`).
Any other sample is held, with the ones that follow it in time (chains, up to LOOKAHEAD + 1 samples each):

- a later sample that continues the released stream proves the held ones outliers: they are dropped and counted
  (``imu.time_outlier`` when the first of them is off the stream in time, else ``imu.spike``);
- a chain of LOOKAHEAD + 1 samples, each within a gap of the one before, is the stream: released in order, so the
  navigator still sees an autopilot reboot (time back to ~0, then consistent) as a reboot and a real gap (IMU
  silent, then resuming consistently) as a gap, LOOKAHEAD samples later. A real rate change faster than the
  limits that persists (a crash) is released the same way; only one the next samples undo within the look-ahead
  (a spike, or a touchdown impact that short, whose Δv GPS then corrects) is dropped.

The first samples of a stream are a jump from nothing: they are held until LOOKAHEAD samples confirm them.
Steps back by up to ``backward_s`` and repeated stamps pass on at once: the navigator drops them (out of order,
duplicate) whatever follows, so there is nothing to wait for. Pure: no clocks; live, replay and simulation call it
through :class:`companion.nav.navigator.Navigator` on the same samples, so they condition alike.
"""

from __future__ import annotations

from collections import Counter

from .types import ImuSample

Rates = tuple[float, float, float, float, float, float]  # ω_ib^b [rad/s] and f^b [m/s²] of one sample
# (sample, its angular and velocity increments as lists (the navigator's, from its finite check), its rates)
Held = tuple[ImuSample, list[float], list[float], Rates]


class ImuGuard:
    """Holds suspect IMU samples for a few samples of look-ahead; see the module docstring."""

    LOOKAHEAD = 2  # samples that confirm a suspect one (a spike up to this long is still recognised)
    STEP_FACTOR = 5.0  # a step longer than this many typical intervals is suspect (a lost packet or two is not)
    MAX_CHAINS = 3  # candidate streams held at once (the oldest goes first)
    # Plausible dynamics, per axis, between two samples Δt apart: |Δω| ≤ GYRO_FLOOR + MAX_ANG_ACCEL·Δt and
    # |Δf| ≤ ACCEL_FLOOR + MAX_JERK·Δt. A 5" racing quad reaches ~300 rad/s² and its full differential thrust
    # ~1000 rad/s²; thrust changes by up to ~10 g within a motor time constant (~30 ms): ~3000 m/s³. The floors
    # cover noise and vibration: the largest sample-to-sample changes in the real logs of /work/shared/data are
    # 1.7 rad/s and 10 m/s² (EuRoC ADIS16448 at 200 Hz, the car's MEMS IMU at 100 Hz, ArduCopter before its crash).
    GYRO_FLOOR_RPS = 3.0
    MAX_ANG_ACCEL_RPS2 = 1000.0
    ACCEL_FLOOR_MPS2 = 30.0
    MAX_JERK_MPS3 = 3000.0

    def __init__(self, counters: Counter[str], backward_s: float, gap_s: float, t0: float | None = None) -> None:
        self.counters = counters
        self.backward_s = backward_s  # steps back up to this long pass on (the navigator's out of order)
        self.gap_s = gap_s  # consecutive samples of a held chain are at most this far apart
        self._t = t0  # time of the last released sample
        self._rates: Rates | None = None  # its rates
        self._dt: float | None = None  # typical interval: a clipped running mean of released steps
        self._max_step_s = gap_s  # a longer step is suspect: STEP_FACTOR × the typical interval, at most a gap
        self._limits = (self.GYRO_FLOOR_RPS, self.MAX_ANG_ACCEL_RPS2, self.ACCEL_FLOOR_MPS2, self.MAX_JERK_MPS3)
        self._chains: list[list[Held]] = []

    @property
    def held(self) -> int:
        """Samples waiting for their look-ahead."""
        return sum(map(len, self._chains))

    def push(self, s: ImuSample, dth: list[float], dv: list[float]) -> tuple[ImuSample, ...]:
        """The samples to integrate now, in order (none while ``s`` or earlier ones wait for their look-ahead)."""
        # The common case inline, on floats (this runs for every sample): nothing held, the sample continues.
        r = self._rates
        if r is not None and not self._chains:
            step = s.time_s - self._t
            if 0.0 < step <= self._max_step_s:
                k = 1.0 / s.dt_s
                w0, w1, w2, f0, f1, f2 = dth[0] * k, dth[1] * k, dth[2] * k, dv[0] * k, dv[1] * k, dv[2] * k
                floor_w, alpha, floor_f, jerk = self._limits
                lw, lf = floor_w + alpha * step, floor_f + jerk * step
                if (
                    abs(w0 - r[0]) <= lw and abs(w1 - r[1]) <= lw and abs(w2 - r[2]) <= lw
                    and abs(f0 - r[3]) <= lf and abs(f1 - r[4]) <= lf and abs(f2 - r[5]) <= lf
                ):  # fmt: skip
                    dt = self._dt  # _step_done, inline
                    d2 = dt + dt
                    dt += ((step if step < d2 else d2) - dt) * 0.0625
                    self._dt = dt
                    m = self.STEP_FACTOR * dt
                    self._max_step_s = m if m < self.gap_s else self.gap_s
                    self._t = s.time_s
                    self._rates = (w0, w1, w2, f0, f1, f2)
                    return (s,)
        return self._push(s, dth, dv)

    def _push(self, s: ImuSample, dth: list[float], dv: list[float]) -> tuple[ImuSample, ...]:
        last = self._t
        rates = _rates(s, dth, dv)
        if last is None:
            fits = False  # the very first samples: confirmed by the ones after them like any other jump
        else:
            step = s.time_s - last
            if -self.backward_s <= step <= 0.0:
                return (s,)  # a repeat or a late sample: dropped by the navigator in any case
            fits = 0.0 < step <= self._max_step_s and self.plausible(self._rates, rates, step)
        if fits and not self._chains:
            return self._release(s, rates)
        # A held chain the sample continues in time and in value outranks the released stream: a real jump in
        # the rates persists, where a spike's next sample returns to the level before it.
        chain = self._continued(s, rates, True)
        if chain is None:
            if fits:
                self._drop_all()
                return self._release(s, rates)
            chain = self._continued(s, rates, False)
        if chain is None:
            self._chains.append([(s, dth, dv, rates)])
            if len(self._chains) > self.MAX_CHAINS:
                self._drop(self._chains.pop(0))
            return ()
        chain.append((s, dth, dv, rates))
        if len(chain) <= self.LOOKAHEAD:
            return ()
        self._chains.remove(chain)
        self._drop_all()
        for h in chain:
            self._release(h[0], h[3])
        return tuple(h[0] for h in chain)

    def _continued(self, s: ImuSample, rates: Rates, in_value: bool) -> list[Held] | None:
        """The held chain ``s`` follows within a gap (and within the dynamics, if ``in_value``), if any."""
        for chain in self._chains:
            tail = chain[-1]
            step = s.time_s - tail[0].time_s
            if 0.0 < step <= self.gap_s and (not in_value or self.plausible(tail[3], rates, step)):
                return chain
        return None

    def plausible(self, a: Rates | None, b: Rates, step: float) -> bool:
        """Whether rates ``b`` can follow rates ``a`` after ``step`` seconds (the dynamics limits)."""
        if a is None:
            return True
        floor_w, alpha, floor_f, jerk = self._limits
        lw, lf = floor_w + alpha * step, floor_f + jerk * step
        return all(abs(x - y) <= lw for x, y in zip(a[:3], b[:3], strict=True)) and all(
            abs(x - y) <= lf for x, y in zip(a[3:], b[3:], strict=True)
        )

    def _step_done(self, step: float) -> None:
        """A released step: the typical interval follows it, clipped at twice its value (an isolated long step
        moves it little, a slower stream soon), and the suspect step with it."""
        dt = self._dt
        d2 = dt + dt
        dt += ((step if step < d2 else d2) - dt) * 0.0625
        self._dt = dt
        m = self.STEP_FACTOR * dt
        self._max_step_s = m if m < self.gap_s else self.gap_s

    def _release(self, s: ImuSample, rates: Rates) -> tuple[ImuSample]:
        if self._dt is None:  # the sample's own interval until steps are seen
            self._dt = min(s.dt_s, self.gap_s)
            self._max_step_s = min(self.STEP_FACTOR * self._dt, self.gap_s)
        if self._t is not None and 0.0 < (step := s.time_s - self._t) <= self.gap_s:
            self._step_done(step)
        self._t = s.time_s
        self._rates = rates
        return (s,)

    def _drop_all(self) -> None:
        for chain in self._chains:
            self._drop(chain)
        self._chains.clear()

    def _drop(self, chain: list[Held]) -> None:
        step = chain[0][0].time_s - self._t if self._t is not None else 0.0
        reason = "imu.spike" if 0.0 < step <= self._max_step_s else "imu.time_outlier"
        self.counters[reason] += len(chain)


def _rates(s: ImuSample, dth: list[float], dv: list[float]) -> Rates:
    k = 1.0 / s.dt_s
    return (dth[0] * k, dth[1] * k, dth[2] * k, dv[0] * k, dv[1] * k, dv[2] * k)
