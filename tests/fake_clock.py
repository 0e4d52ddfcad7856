"""A stand-in for the ``time`` module of companion.onboard.service and companion.onboard.host_clock: host monotonic
time as the test sets it."""


class HostClock:
    def __init__(self) -> None:
        self.ns = 0

    def monotonic_ns(self) -> int:
        return self.ns

    def monotonic(self) -> float:
        return self.ns * 1e-9
